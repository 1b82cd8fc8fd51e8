"""The shipped, trained optimal-slip estimator (ONNX) and its metadata."""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
DEFAULT_MODEL = MODELS_DIR / "slip_mlp.onnx"
DEFAULT_METADATA = MODELS_DIR / "slip_mlp.json"
