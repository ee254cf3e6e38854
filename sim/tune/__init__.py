"""PID tuning in the twin: closed-loop test plans on the full MuJoCo model and the gain search."""
