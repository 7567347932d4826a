"""Where MS-HAB's source is for the tests, and a context that makes it importable for a while.

The vendored copy (MS-HAB main at 07602db) lies in ../shared/vendor/mshab-07602db beside the
repository; $GEOHAT_MSHAB_SRC names another checkout. It is never installed: tests put it on
sys.path for as long as they need it and take it (and every `mshab` module) away afterwards, so
tests of the "mshab is not installed" path still see it absent.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
VENDOR_ENV = "GEOHAT_MSHAB_SRC"


def vendor_path() -> Path:
    """MS-HAB's source: $GEOHAT_MSHAB_SRC, else ../shared/vendor/mshab-07602db."""
    env = os.environ.get(VENDOR_ENV)
    return Path(env) if env else REPO.parent / "shared" / "vendor" / "mshab-07602db"


def vendor_missing_reason() -> str | None:
    """Why MS-HAB's source cannot be used (None when it can)."""
    if (vendor_path() / "mshab").is_dir():
        return None
    return (
        f"MS-HAB's source not found at {vendor_path()} (set ${VENDOR_ENV} to a checkout of "
        "github.com/arth-shukla/mshab at 07602db)"
    )


@contextmanager
def mshab_importable() -> Iterator[Path]:
    """MS-HAB importable inside the block; afterwards its modules (and the synthetic scene's)
    leave sys.modules and its folder sys.path."""
    path = str(vendor_path())
    added = path not in sys.path
    if added:
        sys.path.insert(0, path)
    try:
        yield vendor_path()
    finally:
        if added and path in sys.path:
            sys.path.remove(path)
        for name in [m for m in sys.modules if m == "mshab" or m.startswith("mshab.")]:
            del sys.modules[name]
        sys.modules.pop("tests.helpers.mshab_synthetic", None)
