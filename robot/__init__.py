"""robot: HAL message types and interface, Ackermann kinematics, control loops, safety, the stack, drivers."""
