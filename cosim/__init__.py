"""Co-simulation of the braking system: FMU building, the master, scenarios, metrics, campaigns.

The two entry points under the CLI, re-exported here (loaded on first use, so that importing
``optislip.cosim.build`` stays light):

- ``simulate(scenario, controller=, estimator=, fmi_version=, out_dir=, log=)`` runs one scenario and
  returns a ``Simulation`` (``optislip.cosim.simulation``);
- ``run_campaign(scenarios, workers=, scheduler=, out_dir=, fmi_version=, log=)`` runs the paper's
  experiments (Tables II and III and Figs. 3-4) and writes them into ``out_dir``
  (``optislip.cosim.campaign``).
"""

from __future__ import annotations

import importlib
from typing import Any

from optislip.cosim import build as _build

_EXPORTS = {
    "simulate": "optislip.cosim.simulation",
    "simulate_ssp": "optislip.cosim.simulation",
    "run_and_score": "optislip.cosim.simulation",
    "Simulation": "optislip.cosim.simulation",
    "run_campaign": "optislip.cosim.campaign",
}

__all__ = sorted(_EXPORTS)


def _estimator_exporter() -> Any:
    # imported on first use only: importing optislip.cosim.build stays light
    from optislip.cosim import export

    return export


# The composition root of the FMU build: cosim.build (lower layer) builds the generated estimator FMU
# through cosim.export (higher layer, it uses cosim.build), so the exporter is registered here, not imported there.
_build.register_generator(_estimator_exporter)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'optislip.cosim' has no attribute {name!r}")
