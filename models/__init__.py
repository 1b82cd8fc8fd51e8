"""The shipped, trained optimal-slip estimators (ONNX) and their metadata.

``slip_mlp.onnx`` is the default estimator of the co-simulation (``--estimator mlp``): the improved MLP
trained on closed-loop and on-policy windows (``optislip train --recipe default``, docs/estimator.md).
``paper_mlp.onnx`` is the paper's configuration (``estimator/configs/paper.toml``), kept to reproduce Table I
as published; as an estimator FMU: ``optislip export models/paper_mlp.onnx --out paper.fmu``, then
``--estimator paper.fmu``.
"""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
DEFAULT_MODEL = MODELS_DIR / "slip_mlp.onnx"
DEFAULT_METADATA = MODELS_DIR / "slip_mlp.json"
PAPER_MODEL = MODELS_DIR / "paper_mlp.onnx"
PAPER_METADATA = MODELS_DIR / "paper_mlp.json"
