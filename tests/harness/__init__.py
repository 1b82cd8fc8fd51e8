"""Helpers of the interoperability and hardening tests (libcosim runs, FMU fuzzing, C harness)."""
