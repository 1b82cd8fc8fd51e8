"""The README's result numbers are what the tools print: Table I rows from ``optislip evaluate`` of each shipped
model, and the count of rows of Tables II and III in which the default MLP beats both of the paper's
estimators, recomputed from a fresh campaign's tables."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from optislip.cosim import run_campaign
from optislip.estimator.evaluate import evaluate_model
from optislip.models import MODELS_DIR

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def table_rows(text: str, header_start: str) -> list[list[str]]:
    """The body rows (cells) of the first Markdown table whose header line starts with ``header_start``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows


def test_readme_row_counts_match_a_fresh_campaign(tmp_path):
    run_campaign("paper", out_dir=tmp_path, log=None, progress=False)
    open_loop = table_rows((tmp_path / "table2.md").read_text(), "| Scenario | MLP |")
    # columns: scenario, MLP, MLP (paper), RLS, RLS (paper), ...
    n_open = sum(float(r[1]) < min(float(r[2]), float(r[4])) for r in open_loop)
    closed = table_rows((tmp_path / "table3.md").read_text(), "| Scenario | MLP PI |")
    # columns: scenario, MLP PI, (paper), MLP SMC, (paper), RLS PI, (paper), RLS SMC, (paper)
    n_closed = sum(float(r[1]) < min(float(r[2]), float(r[6])) for r in closed)
    n_closed += sum(float(r[3]) < min(float(r[4]), float(r[8])) for r in closed)
    assert (len(open_loop), len(closed)) == (15, 15)
    readme = " ".join((ROOT / "README.md").read_text().split())
    m = re.search(r"lower than both the paper's MLP and RLS in (\d+) of the 45 rows of Tables II and III: "
                  r"all 30 closed-loop rows and (\d+) of the 15 open-loop rows", readme)
    assert m, "the README's row-count sentence changed: update this test with it"
    assert (int(m.group(1)), int(m.group(2)), n_closed) == (n_open + n_closed, n_open, 30)


@pytest.mark.parametrize("model", ["slip_mlp.onnx", "paper_mlp.onnx"])
def test_readme_table_one_rows_are_what_evaluate_prints(tmp_path, model):
    result = evaluate_model(MODELS_DIR / model, None, tmp_path, log=lambda _: None)
    ours = [f"{result['rmse'][k]:.4f}" for k in ("train", "validation", "test", "reference")]
    row = next(line for line in (ROOT / "README.md").read_text().splitlines()
               if line.startswith(f"| `models/{model}`"))
    assert [c.strip() for c in row.strip().strip("|").split("|")][1:] == ours
