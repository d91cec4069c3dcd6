"""The compiled TD3 step (``td3_kernels``) is the torch step: the same parameters after the same
minibatches, its state carried through ``TD3.state()`` exactly, and padding that stays zero."""

import numpy as np
import pytest
import torch

from avi_orch.config import ConfigError
from avi_orch.learners.td3 import TD3, TD3Config
from avi_orch.learners.td3_kernels import CompiledTD3, level
from avi_orch.task import parse_task

BOUND = np.array([1.0, np.pi / 2])


def filled(engine: str, seed: int = 0, noise: float = 0.0, hidden: tuple[int, int] = (30, 30)) -> TD3:
    """A 4-input learner whose replay holds 2,000 random transitions (the same for every seed)."""
    cfg = TD3Config(hidden=hidden, batch_size=64, buffer_size=5000, target_noise=noise, actor_every=2,
                    engine=engine)
    agent = TD3(4, 2, BOUND, cfg, seed)
    rng = np.random.default_rng(123)
    for _ in range(2000):
        agent.buffer.add(rng.normal(size=4) * 5, rng.uniform(-1, 1, 2), -rng.uniform(0, 20), rng.normal(size=4) * 5,
                         bool(rng.random() < 0.05))
    return agent


def params(agent: TD3) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v.clone() for name in ("actor", "critics", "actor_target", "critics_target")
            for k, v in getattr(agent, name).state_dict().items()}


def test_the_compiled_step_matches_the_torch_step_on_the_same_minibatches() -> None:
    ref, fast = filled("torch"), filled("compiled")
    for _ in range(3):  # some torch steps first: the compiled engine takes over a live Adam state
        ref.update()
    fast.load_state(ref.state(), rngs=False)
    for step in range(8):  # critic steps, actor steps (every 2nd) and target updates (every 2nd)
        out = fast.update()
        batch = tuple(torch.from_numpy(a[fast.compiled.idx]) for a in
                      (ref.buffer.obs, ref.buffer.act, ref.buffer.rew, ref.buffer.next_obs, ref.buffer.done))
        ref._sample = lambda b=batch: b
        expected = ref.update_autograd()
        assert out["critic_loss"] == pytest.approx(expected["critic_loss"], rel=1e-5), step
        assert ("actor_loss" in out) == ("actor_loss" in expected)
    fast.state()  # pushes the compiled state into the torch modules
    a, b = params(ref), params(fast)
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-5, atol=1e-6), k
    for opt in ("actor_opt", "critic_opt"):
        sa, sb = getattr(ref, opt).state_dict()["state"], getattr(fast, opt).state_dict()["state"]
        for i in sa:
            assert float(sa[i]["step"]) == float(sb[i]["step"])
            assert torch.allclose(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"], rtol=1e-4, atol=1e-9)


def test_state_round_trips_exactly_and_shares_no_memory_with_the_arena() -> None:
    agent = filled("compiled", noise=0.2)
    for _ in range(5):
        agent.update()
    state = agent.state()
    twin = filled("compiled", seed=9, noise=0.2)
    twin.load_state(state)  # the RNG too: both now draw the same minibatches and noise
    for name in ("actor_flat", "actor_target_flat", "actor_m", "actor_v", "critics_flat", "critics_target_flat",
                 "critics_m", "critics_v", "counts"):  # all but the gradient buffers
        assert np.array_equal(*(getattr(level(c.arena, c.dims, c.counts, c.hp, c.bound), name)
                                for c in (agent.compiled, twin.compiled))), name
    agent.compiled.arena[:] += 1.0  # torch's copy must not move with the arena
    assert all(torch.equal(v, params(twin)[k]) for k, v in params(twin).items())
    agent.compiled.arena[:] -= 1.0
    agent.compiled.pull()  # back to the torch state
    for _ in range(4):
        assert agent.update() == twin.update()


def test_padding_units_stay_zero() -> None:
    agent = filled("compiled", noise=0.2, hidden=(30, 29))  # padded to 32 and 32
    for _ in range(20):
        agent.update()
    c = agent.compiled
    lv = level(c.arena, c.dims, c.counts, c.hp, c.bound)
    assert np.all(lv.actor.w1[:, 30:] == 0) and np.all(lv.actor.b1[30:] == 0)
    assert np.all(lv.actor.w2[30:] == 0) and np.all(lv.actor.w2[:, 29:] == 0) and np.all(lv.actor.w3[29:] == 0)
    assert np.all(lv.critics.w2h[:, 30:] == 0) and np.all(lv.critics.w2h[:, :, 29:] == 0)
    assert np.all(lv.critics.w3[:, 29:] == 0) and np.all(lv.critics.b2[:, 29:] == 0)
    assert np.any(lv.critics.w2h[:, :30, :29] != 0)


def test_compiled_actions_are_the_torch_actor_s() -> None:
    agent = filled("compiled")
    for _ in range(4):
        agent.update()
    x = np.random.default_rng(0).normal(size=(100, 4))
    small, big = agent.policy(x[:10]), agent.policy(x)  # compiled rows; torch after push_actor
    assert np.allclose(small, big[:10], atol=1e-6)
    assert isinstance(agent.compiled, CompiledTD3)


def test_the_compiled_engine_needs_raw_observations() -> None:
    text = """
name = "t"
algorithm = "a-avi"
[env]
kind = "rooms"
layout = "nine-rooms"
[learner]
kind = "td3"
engine = "compiled"
observation_normalization = "running"
"""
    with pytest.raises(ConfigError, match="engine"):
        parse_task(text)
