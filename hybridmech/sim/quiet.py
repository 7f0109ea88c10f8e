"""MuJoCo's warnings kept out of the user's folder.

MuJoCo prints every warning and appends it to MUJOCO_LOG.TXT in the current folder. hybridmech
detects what they warn of itself (non-finite numbers in the model, a diverging state) and says
so in one line, so while it loads, assembles or simulates a model the warnings go nowhere; the
previous handler is restored after.
"""

from __future__ import annotations

import contextlib

import mujoco


@contextlib.contextmanager
def quiet_mujoco():
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(_drop_warning)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _drop_warning(message: str) -> None:
    pass
