"""``mpc_rate_map``: how the rotor-model MPC's plan becomes the world's rate command (``acmpc.policy.mpc_action``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from acmpc.config import TrainConfig
from acmpc.policy import ActionScale, MPCActor, mpc_action
from quadrace import ConfigError
from quadrace.drone import load_drone
from quadrace.rate_controller import rate_loop_lead
from quadrace.sim import Simulator
from quadrace.track import load_track


def _one_step(drone, commands, w0):
    """Body rates (k, 3) after one 50 Hz control step from rest at w0 with rate commands (k, 3)."""
    sim = Simulator(drone, load_track("hover"), len(commands), "nominal")
    k = len(commands)
    sim.set_state(np.arange(k), np.tile([0.0, 0.0, 5.0], (k, 1)), np.tile([1.0, 0, 0, 0], (k, 1)),
                  omega=np.tile(w0, (k, 1)))
    sim.step(np.column_stack([np.full(k, drone.gravity), commands]))
    return sim.state().omega


@pytest.mark.parametrize("motor_tau, inverse_within, predicted_beyond", [(1e-4, 0.03, 0.5), (0.033, 0.8, 0.85)])
def test_rate_loop_inverse_reaches_the_planned_rate(motor_tau, inverse_within, predicted_beyond):
    """Without motor lag the inverse command reaches the MPC's omega_1 in one control step (the P loop is
    inverted exactly), the predicted one a third of the way; with the 4s drone's 33 ms motor lag (not inverted)
    the inverse still gets closer."""
    drone = load_drone("4s").replace(motor_tau=motor_tau)
    w0, dw = np.array([0.5, -0.3, 0.2]), np.array([1.0, -0.8, 0.5])
    lead = rate_loop_lead(drone, 0.02)
    np.testing.assert_allclose(lead, 1 / (1 - np.exp(-np.array([20.0, 20.0, 10.0]) * 0.02)))
    w = _one_step(drone, np.array([w0 + dw, w0 + lead * dw]), w0)
    err_pred, err_inv = np.abs(w[0] - (w0 + dw)) / np.abs(dw), np.abs(w[1] - (w0 + dw)) / np.abs(dw)
    assert np.all(err_inv < inverse_within) and np.all(err_pred > predicted_beyond)
    assert np.all(err_inv < err_pred)


def test_mpc_action_maps_and_is_differentiable():
    x = torch.zeros(2, 3, 13, dtype=torch.float64)
    x[0, :, 10:13] = torch.tensor([0.5, -0.3, 0.2], dtype=torch.float64)
    x[1, :, 10:13] = torch.tensor([1.5, -1.1, 0.7], dtype=torch.float64)
    x.requires_grad_(True)
    u = torch.full((2, 3, 4), 2.0, dtype=torch.float64)
    lead = torch.tensor([3.0, 3.0, 5.5], dtype=torch.float64)
    a = mpc_action("rotor", u, x, 0.8, lead)
    np.testing.assert_allclose(a[:, 0].detach(), 10.0)
    np.testing.assert_allclose(a[0, 1:].detach(), [0.5 + 3.0, -0.3 - 2.4, 0.2 + 2.75])
    np.testing.assert_allclose(mpc_action("rotor", u, x, 0.8)[0, 1:].detach(), [1.5, -1.1, 0.7])
    a[:, 1:].sum().backward()
    np.testing.assert_allclose(x.grad[1, 0, 10:13], lead)  # d cmd / d omega_1 = lead
    np.testing.assert_allclose(x.grad[0, 0, 10:13], 1 - lead)


def test_actor_with_the_inverse_map_commands_omega0_plus_lead_times_the_planned_change():
    drone = load_drone("4s")
    scale = ActionScale(np.array([0.0, -10, -10, -4]), np.array([45.0, 10, 10, 4]), np.array([9.81, 0, 0, 0]))
    torch.manual_seed(0)
    actor = MPCActor(8, drone, scale, hidden=[16], rate_map="rate_loop_inverse")
    x0 = torch.zeros(4, 13)
    x0[:, 3] = 1.0
    x0[:, 10:13] = torch.tensor([0.2, -0.1, 0.05])
    out = actor(torch.randn(4, 8), x0, actor.hover_u(4))
    cmd = x0[:, 10:13].double() + actor.rate_lead * (out.x[1, :, 10:13].double() - x0[:, 10:13].double())
    want = scale.to_normalized_t(torch.cat([out.u[0].sum(-1, keepdim=True).double() / drone.mass, cmd], -1))
    np.testing.assert_allclose(out.mean.detach(), want.clamp(-1, 1).detach(), atol=1e-5)
    with pytest.raises(ValueError, match="rotor model"):
        MPCActor(8, drone, scale, hidden=[16], mpc_model="ctbr", rate_map="rate_loop_inverse")


def test_config_refuses_the_inverse_map_for_ctbr():
    with pytest.raises(ConfigError, match="mpc_rate_map"):
        TrainConfig(agent="acmpc", mpc_model="ctbr", mpc_rate_map="rate_loop_inverse").validate()
    with pytest.raises(ConfigError, match="mpc_rate_map"):
        TrainConfig(mpc_rate_map="sideways").validate()
    assert TrainConfig().mpc_rate_map == "predicted"
