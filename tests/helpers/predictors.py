"""A stand-in predictor for the view tests."""

import mujoco
import numpy as np


class ConstantVelocity:
    """A real predictor with the deployment API of ``hybridmech.load_predictor``: it extrapolates
    the last measured velocity and computes end-effector positions by MuJoCo forward kinematics."""

    def __init__(self, model, *, rate_hz=100, input_frames=10, horizon=10):
        self.model, self.data = model, mujoco.MjData(model)
        self.rate_hz, self.input_frames, self.horizon = rate_hz, input_frames, horizon

    def predict(self, q, qd, tau):
        assert q.shape == qd.shape == tau.shape == (self.input_frames, self.model.nq)
        steps = np.arange(1, self.horizon + 1)[:, None] / self.rate_hz
        return q[-1] + steps * qd[-1]

    def fk(self, q):
        out = []
        for row in np.asarray(q).reshape(-1, self.model.nq):
            self.data.qpos[:] = row
            mujoco.mj_kinematics(self.model, self.data)
            out.append(self.data.site("ee").xpos.copy())
        return np.array(out).reshape(*np.shape(q)[:-1], 3)
