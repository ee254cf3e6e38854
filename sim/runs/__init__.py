"""Runs in the twin: one patrol, repeated patrols of a timeline, open-loop drives, recordings, and
the atomic writing of their outputs."""
