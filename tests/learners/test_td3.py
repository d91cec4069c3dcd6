"""TD3 learner: it improves a trivial edge, and its state (torch) and replay buffer (npz) round-trip exactly."""

import dataclasses
import io

import numpy as np
import pytest
import torch

from avi_orch.learners.td3 import TD3, TD3Config

CFG = TD3Config(hidden=(64, 64), exploration_std=0.3, target_noise=0.1, target_noise_clip=0.3, buffer_size=5000,
                gamma=0.9)


def episode(agent, explore, train, rng, warmup=False):
    """A 1-D edge: start at 0, the target region is x >= 1; x' = x + 0.1 a, reward -|x' - 1|.

    As an option's episode, it ends on entering the target or after 20 steps.
    """
    x, total = np.zeros(1, np.float32), 0.0
    for _ in range(20):
        a = rng.uniform(-1, 1, size=1) if warmup else agent.act(x, explore)
        nx = x + 0.1 * a.astype(np.float32)
        r = -abs(float(nx[0]) - 1.0)
        reached = bool(nx[0] >= 1.0)
        agent.remember(x, a, r, nx, reached)
        if train:
            agent.update()
        x, total = nx, total + r
        if reached:
            break
    return total


def run(agent, episodes, rng):
    for _ in range(episodes):
        episode(agent, True, True, rng)


def test_td3_improves_a_trivial_edge():
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    agent = TD3(1, 1, 1.0, CFG, seed=0)
    before = episode(agent, False, False, rng)
    for _ in range(10):
        episode(agent, True, False, rng, warmup=True)
    run(agent, 60, rng)
    after = episode(agent, False, False, rng)
    assert after > before + 5 and after > -6  # the optimum is -4.5 (full speed), standing still -20


@pytest.mark.parametrize("normalization", ["none", "running"])
def test_state_round_trip_continues_bit_identically(normalization):
    torch.set_num_threads(1)
    cfg = dataclasses.replace(CFG, observation_normalization=normalization)
    a = TD3(1, 1, 1.0, cfg, seed=1)
    rng_a = np.random.default_rng(1)
    for _ in range(5):
        episode(a, True, False, rng_a, warmup=True)
    run(a, 3, rng_a)
    blob, replay = io.BytesIO(), io.BytesIO()
    torch.save(a.state(), blob)
    np.savez(replay, **a.replay())
    env_state = rng_a.bit_generator.state
    run(a, 3, rng_a)  # uninterrupted

    b = TD3(1, 1, 1.0, cfg, seed=99)  # a fresh process would build it with any seed, then load
    blob.seek(0)
    replay.seek(0)
    with np.load(replay, allow_pickle=False) as arrays:
        b.load_state(torch.load(blob, weights_only=True), dict(arrays))
    rng_b = np.random.default_rng()
    rng_b.bit_generator.state = env_state
    run(b, 3, rng_b)
    for (k, p), q in zip(a.actor.state_dict().items(), b.actor.state_dict().values(), strict=True):
        assert torch.equal(p, q), k
    assert len(a.buffer) == len(b.buffer) > 0
    np.testing.assert_array_equal(a.buffer.obs, b.buffer.obs)
    if normalization == "running":
        assert a.normalizer.count == b.normalizer.count > 0
        np.testing.assert_array_equal(a.normalizer.m2, b.normalizer.m2)


def test_running_normalizer_standardises_with_the_observations_trained_on():
    """Its statistics are the mean and variance of every remembered observation; the agent acts on the
    standardised observation, and the option's actor built from the stored state acts the same."""
    from avi_orch.learners.td3 import TD3Learner

    cfg = dataclasses.replace(CFG, observation_normalization="running")
    agent = TD3(3, 2, np.array([1.0, 2.0]), cfg, seed=0)
    rng = np.random.default_rng(0)
    seen = rng.normal([14.0, -3.0, 0.0], [2.0, 0.5, 1e-3], size=(400, 3))
    for obs in seen:
        agent.remember(obs, np.zeros(2), 0.0, obs, False)
    np.testing.assert_allclose(agent.normalizer.mean, seen.mean(0), rtol=1e-12)
    np.testing.assert_allclose(agent.normalizer.m2 / agent.normalizer.count, seen.var(0), rtol=1e-9)
    probe = torch.tensor([[14.0, -3.0, 0.5], [20.0, -3.5, 0.0]])
    z = agent.normalizer(probe)
    expected = (probe.double() - seen.mean(0)) / np.sqrt(seen.var(0) + 0.01)
    torch.testing.assert_close(z, expected.float().clamp(-10, 10))
    assert abs(float(z[0, 2]) - 5.0) < 1e-3 and z[0, 0].abs() < 0.2  # floored variance: not blown up

    class Problem:
        action_scale = np.array([1.0, 2.0])

    option = TD3Learner.actor(None, agent.state(), Problem())
    np.testing.assert_allclose(option(probe.numpy()), agent.act(probe.numpy(), explore=False), rtol=1e-6)
    raw = TD3(3, 2, np.array([1.0, 2.0]), CFG, seed=0)  # the same networks without the normaliser
    assert not np.allclose(TD3Learner.actor(None, raw.state(), Problem())(probe.numpy()), option(probe.numpy()))


def test_replay_buffer_state_round_trips_and_shrinks_to_the_newest():
    a = TD3(1, 1, 1.0, TD3Config(hidden=(8, 8), buffer_size=4), seed=0)
    for i in range(6):  # the ring wraps: it holds 4, 5, 2, 3 and writes at 2 next
        a.buffer.add(np.array([i]), np.array([0.0]), float(i), np.array([i + 1]), False)
    assert a.replay()["rew"].tolist() == [4, 5, 2, 3] and int(a.replay()["ptr"]) == 2
    same = TD3(1, 1, 1.0, TD3Config(hidden=(8, 8), buffer_size=4), seed=0)
    same.buffer.load(a.replay())  # same capacity: the exact ring
    assert same.replay()["rew"].tolist() == [4, 5, 2, 3] and same.buffer.ptr == 2 and same.buffer.full
    small = TD3(1, 1, 1.0, TD3Config(hidden=(8, 8), buffer_size=3), seed=0)
    small.buffer.load(a.replay())  # smaller: the newest three, oldest first
    assert small.replay()["rew"].tolist() == [3, 4, 5] and small.buffer.full


def test_twin_critic_is_two_reference_critics():
    """The stacked module computes, per critic, observation → h0 → concat action → h1 → 1 with the same weights."""
    import torch

    from avi_orch.learners.td3 import TwinCritic

    torch.manual_seed(0)
    twin = TwinCritic(5, 3, (7, 6))
    obs, act = torch.randn(4, 5), torch.randn(4, 3)
    q = twin(obs, act)
    assert q.shape == (2, 4)
    for k in range(2):
        h = torch.relu(obs @ twin.w1[k] + twin.b1[k])
        w2 = torch.cat([twin.w2h[k], twin.w2a[k]])  # the reference's Linear(h0 + act_dim, h1) on [h, a]
        h = torch.relu(torch.cat([h, act], 1) @ w2 + twin.b2[k])
        torch.testing.assert_close(q[k], (h @ twin.w3[k] + twin.b3[k]).squeeze(-1))
    torch.testing.assert_close(twin.first(obs, act), q[0])
    bound = 1 / (7 + 3) ** 0.5  # nn.Linear's init on the joint layer's fan-in
    assert twin.w2h.abs().max() <= bound and twin.w2a.abs().max() <= bound


def test_hand_written_gradients_equal_autograd_step_for_step():
    """``update`` (hand-written backprop) and ``update_autograd`` give the same gradients, losses and
    weights over many steps, Huber's linear branch and the actor's tanh saturation included."""
    import copy

    cfg = TD3Config(hidden=(16, 12), batch_size=32, buffer_size=500, exploration_std=3.0)
    rng = np.random.default_rng(1)
    bound = np.array([2.0, 0.5, 1.0])
    manual = TD3(5, 3, bound, cfg, 0)
    for _ in range(200):  # rewards far from Q, so some TD errors exceed Huber's δ = 1
        manual.buffer.add(rng.normal(size=5), rng.uniform(-bound, bound), rng.normal(scale=5), rng.normal(size=5),
                          bool(rng.random() < 0.2))
    auto = copy.deepcopy(manual)
    auto._backprop = None  # the deep copy's grad buffers stay attached to its own parameters
    for step in range(30):
        torch.manual_seed(step)
        out_m = manual.update()
        torch.manual_seed(step)
        out_a = auto.update_autograd()
        assert out_m.keys() == out_a.keys()
        for k in out_m:
            assert abs(out_m[k] - out_a[k]) <= 1e-5 * max(1.0, abs(out_a[k])), (step, k)
        for (name, pm), pa in zip(manual.actor.named_parameters(), auto.actor.parameters(), strict=True):
            torch.testing.assert_close(pm.grad, pa.grad, rtol=1e-5, atol=1e-6, msg=f"actor {name}, step {step}")
        for (name, pm), pa in zip(manual.critics.named_parameters(), auto.critics.parameters(), strict=True):
            torch.testing.assert_close(pm.grad, pa.grad, rtol=1e-5, atol=1e-6, msg=f"critic {name}, step {step}")
    for pm, pa in zip(manual._online_params + manual._target_params, auto._online_params + auto._target_params,
                      strict=True):
        torch.testing.assert_close(pm, pa, rtol=1e-4, atol=1e-5)
    assert manual.train_steps == auto.train_steps == 30


def test_adam_step_is_the_optimizers_step_bit_for_bit():
    from avi_orch.learners.td3 import adam_step

    torch.manual_seed(0)
    nets = [torch.nn.Linear(4, 3) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    opts = [torch.optim.Adam(n.parameters(), lr=1e-2, fused=True) for n in nets]
    for _ in range(5):
        x = torch.randn(8, 4)
        for n, opt, stepper in zip(nets, opts, (lambda o: o.step(), adam_step), strict=True):
            opt.zero_grad()
            n(x).square().sum().backward()
            stepper(opt)
    for a, b in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        assert torch.equal(a, b)
    sa, sb = opts[0].state_dict()["state"], opts[1].state_dict()["state"]
    assert all(torch.equal(sa[i][k], sb[i][k]) for i in sa for k in sa[i])
