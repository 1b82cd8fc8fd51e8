"""The package's one version number and the metadata every generated FMU carries.

``__version__`` is the single source: pyproject.toml reads it (``[tool.setuptools.dynamic]``), the
model descriptions and the estimator FMU manifests write it.
"""

from __future__ import annotations

import os
import time

__version__ = "0.1.0"

AUTHOR = "the optislip developers"
LICENSE = "BSD-3-Clause"
COPYRIGHT = "Copyright (c) 2026 the optislip developers"


def generation_date_and_time() -> str:
    """The ``generationDateAndTime`` of a model description (xs:dateTime, UTC, seconds).

    ``$SOURCE_DATE_EPOCH`` (https://reproducible-builds.org/specs/source-date-epoch/) overrides the real
    time, so that a reproducible build gives byte-identical FMUs; ValueError if it is not a non-negative
    integer count of seconds.
    """
    env = os.environ.get("SOURCE_DATE_EPOCH")
    if env is None or env == "":
        seconds = int(time.time())
    else:
        try:
            seconds = int(env)
        except ValueError:
            seconds = -1
        if seconds < 0 or seconds > 253402300799:  # up to 9999-12-31T23:59:59Z, what xs:dateTime holds here
            raise ValueError(f"SOURCE_DATE_EPOCH = {env!r}: expected a non-negative integer number of seconds "
                             "since 1970-01-01 UTC")
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(seconds))
