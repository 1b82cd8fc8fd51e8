"""The optional dependencies of the estimator package: one clear line naming the extra to install."""

from __future__ import annotations

TRAIN_EXTRA_HINT = "pip install 'optislip[train]'"


class MissingExtraError(ValueError):
    """A command needs an optional dependency that is not installed (the message names the extra)."""


def require_torch() -> None:
    """Raise :class:`MissingExtraError` (one line: what is missing and what to install) without torch."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise MissingExtraError(f"training needs PyTorch, which is not installed; install the train extra: "
                                f"{TRAIN_EXTRA_HINT}") from None
