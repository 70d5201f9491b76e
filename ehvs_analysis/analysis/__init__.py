"""Analysis of runs and loops: metrics, linearization, stability margins, PID tuning."""
