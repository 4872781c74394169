"""Runs: processes and their supervision, lockstep runs, real-time loops, fault injection, verdicts,
calibration, soak."""
