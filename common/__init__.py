"""Shared physics and utilities, below every other layer: ``optislip.cosim``, ``optislip.estimator`` and the
FMU build all import from here, and nothing here imports from them (see docs/architecture.md)."""
