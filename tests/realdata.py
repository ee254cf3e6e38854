"""Where the real logs and images are: ``shared/realdata`` beside the repository (or beside the folder
that holds its worktree), or the folder ``SPR_REALDATA`` names. Tests that need them skip where absent."""

from __future__ import annotations

import os
from pathlib import Path

HUSKY_BAG = "robot_localization_test1_husky.bag"
XSENS_BAG = "robot_localization_groovy_test1_xsens.bag"
JACKAL_BAG = "robot_localization_test2_jackal.bag"


def real_data_folder() -> Path:
    """The folder of the real data (it may not exist)."""
    if os.environ.get("SPR_REALDATA"):
        return Path(os.environ["SPR_REALDATA"])
    here = Path(__file__).resolve().parent.parent
    for up in here.parents:
        if (up / "shared" / "realdata").is_dir():
            return up / "shared" / "realdata"
    return here.parent / "shared" / "realdata"
