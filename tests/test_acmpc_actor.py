"""AC-MPC actor: the deterministic action is the MPC's own solution; MPVE pieces on known trajectories."""

import numpy as np
import pytest
import torch

from acmpc.config import TrainConfig
from acmpc.mpve import predicted_obs_and_rewards
from acmpc.policy import ActionScale
from acmpc.ppo import make_agent, make_env
from quadrace.rotations import quat_from_yaw, quat_to_matrix
from quadrace.tasks import hover, racing


@pytest.mark.parametrize("mpc_model", ["rotor", "ctbr", "ctbr_loop"])
def test_deterministic_action_is_the_mpc_solution(mpc_model):
    torch.manual_seed(0)
    cfg = TrainConfig(track="hover", agent="acmpc", mpc_model=mpc_model, hidden=[16, 16], horizon=3)
    env = make_env(cfg, num_envs=5, seed=1)
    obs, _ = env.reset(seed=1)
    agent = make_agent(cfg, env)
    with torch.no_grad():  # non-trivial costs
        agent.actor.costmap.net[-1].weight.normal_(0, 0.5)
    actor = agent.actor
    nx = actor.model.nx
    x0 = torch.as_tensor(env.mpc_state()[:, :nx], dtype=torch.float32)
    o = torch.as_tensor(obs)
    with torch.no_grad():
        out = actor(o, x0, None)
        C, c = actor.costmap(o)
        x0c = x0.clone()
        x0c[:, :3] = 0.0
        sol = actor.mpc(x0c, C, c)  # an independent call of the solver
    m = env.drone.mass
    if mpc_model == "rotor":
        expected = torch.cat([sol.u[0].sum(-1, keepdim=True) / m, sol.x[1, :, 10:13]], dim=-1)
    else:
        expected = torch.cat([sol.u[0, :, :1] / m, sol.u[0, :, 1:4]], dim=-1)
    scale = ActionScale.for_env(env)
    deployed = scale.to_physical(out.mean.numpy())
    np.testing.assert_allclose(deployed, np.clip(expected.numpy(), env.action_low, env.action_high), atol=1e-4)
    assert not out.failed.any()


def test_action_scale_roundtrip_and_hover_centre():
    env = make_env(TrainConfig(track="hover"), num_envs=1)
    s = ActionScale.for_env(env)
    np.testing.assert_allclose(s.to_physical(np.zeros(4)), env.hover_action)
    a = np.array([[30.0, -3.0, 9.0, 1.0], [2.0, 0.5, -10.0, -4.0]])
    back = s.to_physical(s.to_normalized_t(torch.as_tensor(a)).numpy())
    np.testing.assert_allclose(back, a, atol=1e-9)


def test_mpve_rewards_and_obs_on_a_straight_line_through_a_gate():
    env = make_env(TrainConfig(track="circle"), num_envs=1)
    track = env.track
    g = track.gate_pos[0]  # pass direction +y
    p0 = g - np.array([0.0, 0.15, 0.0])
    H, B = 3, 1
    q = quat_from_yaw(0.3)
    x = np.zeros((H + 1, B, 13))
    x[..., 3:7] = q
    x[..., 7:10] = [0.0, 5.0, 0.0]
    for t in range(H + 1):  # drone-centred positions along +y, 0.1 m per step
        x[t, :, :3] = [0.0, 0.1 * t, 0.0]
    omega = np.tile([0.1, -0.2, 0.3], (H + 1, B, 1))
    obs, rew = predicted_obs_and_rewards(track, x, p0[None], np.array([0]), omega)
    p = x[..., :3] + p0
    # step 0->1 ends at g - 0.05: progress toward gate 0; step 1->2 crosses it (+10); after that gate 1 is the target
    g1 = track.gate_pos[1]
    w = 0.01 * np.linalg.norm([0.1, -0.2, 0.3])
    exp0 = np.linalg.norm(g - p[0, 0]) - np.linalg.norm(g - p[1, 0]) - w
    exp1 = np.linalg.norm(g - p[1, 0]) - np.linalg.norm(g - p[2, 0]) - w + 10.0
    exp2 = np.linalg.norm(g1 - p[2, 0]) - np.linalg.norm(g1 - p[3, 0]) - w
    np.testing.assert_allclose(rew[:, 0], [exp0, exp1, exp2], atol=1e-12)
    corners = track.gate_corners()
    R = quat_to_matrix(q)[None]
    np.testing.assert_allclose(obs[0], racing.observation(track, corners, np.array([0]), p[0], R, x[0, :, 7:10]))
    np.testing.assert_allclose(obs[3], racing.observation(track, corners, np.array([1]), p[3], R, x[3, :, 7:10]))


def test_mpve_hover_rewards_match_task():
    env = make_env(TrainConfig(track="hover"), num_envs=2)
    rng = np.random.default_rng(0)
    x = np.zeros((3, 2, 13))
    x[..., :3] = rng.normal(size=(3, 2, 3))
    x[..., 3] = 1.0
    x[..., 7:10] = rng.normal(size=(3, 2, 3))
    w = rng.normal(size=(3, 2, 3))
    p0 = np.array([[0, 0, 5.0], [1, 1, 4.0]])
    _, rew = predicted_obs_and_rewards(env.track, x, p0, np.zeros(2, dtype=np.int64), w)
    exp = hover.step_reward(env.track.target, x[1:, :, :3] + p0, np.broadcast_to(np.eye(3), (2, 2, 3, 3)),
                            x[1:, :, 7:10], w[1:])
    np.testing.assert_allclose(rew, exp)
