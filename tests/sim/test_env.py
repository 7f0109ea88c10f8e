import numpy as np
import pytest

from hybridmech.sim import env


@pytest.mark.parametrize("dof", [6, 10])
def test_dm_env_steps_finite_with_random_actions(dof):
    environment = env.load(dof, seed=0)
    spec = environment.action_spec()
    step = environment.reset()
    assert set(step.observation) == {"qpos", "qvel", "reference"}
    rng = np.random.default_rng(0)
    for _ in range(1000):
        step = environment.step(rng.uniform(spec.minimum, spec.maximum))
        assert np.isfinite(step.observation["qpos"]).all() and np.isfinite(step.reward)
    assert environment.physics.data.time == pytest.approx(1.0)


def test_dm_control_viewer_contract():
    """dm_control tooling needs specs that describe what step returns."""
    environment = env.load(6, seed=1)
    obs_spec = environment.observation_spec()
    step = environment.reset()
    for key, value in step.observation.items():
        assert obs_spec[key].shape == np.shape(value)
