"""How the suite spreads over pytest-xdist workers (``pytest -n 2``): the order of the files and which worker
runs them, never which tests run or what they check.

- Whole files per worker (xdist's ``loadfile``): a module-scoped fixture (test_platforms' all-platform
  release build, a campaign, a recipe's training) is set up once, not once on each worker.
- The longest files first (longest processing time first): the files that start last are short ones, so the
  workers finish together instead of one waiting on the other's long file.

Without ``-n`` the same order applies to the serial run (the suite does not depend on the order).
"""

from __future__ import annotations

from typing import Any

# The files of the longest wall time, longest first (junit times of a `pytest -n 2` run on the 2-core machine).
# The other files keep their collection order behind these; tests/test_suite_setup.py fails on a name that
# is no test file, so a rename updates this list.
RUN_FIRST = (
    "test_platforms.py",  # the longest by far: the all-platform release build, the wine and qemu runs
    "test_hardening.py",
    "test_recipe.py",
    "test_closed_loop_data.py",
    "test_slip_estimator_fmu.py",
    "test_hostile_onnx.py",
    "test_readme_numbers.py",
    "test_parity.py",
    "test_packaging.py",
    "test_build.py",
    "test_friction_table.py",
    "test_hostile_cli.py",
    "test_codegen_ops.py",
    "test_domain_training.py",
    "test_examples.py",
)


def file_rank(path_name: str) -> int:
    """Where a test file starts: its place in :data:`RUN_FIRST`, else after all of them."""
    try:
        return RUN_FIRST.index(path_name)
    except ValueError:
        return len(RUN_FIRST)


def order_items(items: list[Any]) -> None:
    """Sort collected items in place: the :data:`RUN_FIRST` files first; stable, so the tests of one file
    and the other files keep pytest's order (every xdist worker computes the same order)."""
    items.sort(key=lambda item: file_rank(item.path.name))


def make_scheduler(config: Any, log: Any) -> Any:
    """xdist's scheduler for ``-n N``: whole files per worker in the collection order (the order above).

    Replaces xdist's ``load`` (what ``-n N`` alone gives; so also an explicit ``--dist load``), which would
    split a file's tests over the workers and set its module fixtures up on each; any other ``--dist``
    (``each``, ``loadscope``, ``worksteal``, ...) is left to xdist.
    """
    if config.getvalue("dist") != "load":
        return None
    from xdist.scheduler import LoadFileScheduling

    config.option.loadscopereorder = False  # xdist would put the files with the most tests first instead
    return LoadFileScheduling(config, log)
