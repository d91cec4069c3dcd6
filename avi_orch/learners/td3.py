"""TD3 (Fujimoto et al. 2018) in torch, with the reference's ant settings (facts §3.4).

Written to be read top to bottom, CleanRL style. ``TD3.state()`` returns every
piece of learner state (actor, critics, targets, optimiser states, the replay
buffer and counters) as tensors, so it can be saved with ``torch.save`` and
loaded with ``weights_only=True``; that is how the state carries across A-AVI
rounds and checkpoints.

Where the paper and the code differ we follow the code, as marked: one
gradient step per env step, the actor updated every step (no delayed policy
update), target networks updated every 2 train steps.

``train_td3`` trains one edge's option for a round (facts §3.2, §3.4) in the
edge MDP of any family (``Problem.edge_env``): start states from D_source, the
episode ends on entering any other region, on a collision, or after
``max_steps + 1`` steps, reward −‖xy − centre(target)‖ each step. Deliberate
change (Q17): a timeout is *not* a terminal for the TD
target (``timeout_terminal = false``); the reference's behaviour is
``timeout_terminal = true``.

Speed (measured in bench/ant_bench.py against bench/plain_td3.py): both critics
as one module with stacked weights (one batched matmul per layer, one optimiser
step), gradients written by hand into preallocated buffers (``_Backprop``; the
actor's loss reaches the action through critic 1 without critic weight
gradients), one call of the fused Adam kernel per optimiser (``adam_step``) and
one foreach lerp for the target networks; output layers with one column as a
multiply and a sum (``last_layer``), activations in place. One update at the
ant's sizes is then 0.62 of the plain loop's and 0.85 of the same step by
autograd (``update_autograd``; interleaved bursts, ``update_bursts``). Three
quarters of it are the matmuls themselves: about 129M multiply-adds, which this
machine's cores (AVX2 and FMA, no AVX-512 or AMX; bf16 matmuls run at about 3
GFLOP/s, so there is no bf16 option) do at 70-89 GFLOP/s: 2.9-3.2 ms at best
(docs/RESULTS.md, "TD3's train step"). The env step (one mujoco call) is about a
tenth of a training step.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn

from avi_orch.config import Need, factor, need, setting
from avi_orch.families.base import Actor as PolicyActor
from avi_orch.families.base import EdgeMDP, Problem, Spaces, StartSampler
from avi_orch.learners.base import (
    Learner,
    StopRule,
    TrainJob,
    TrainOutput,
    load_arrays,
    load_checkpoint,
    save_atomically,
)
from avi_orch.learners.policy import MAX_WIDTH, network_size
from avi_orch.learners.td3_kernels import CompiledTD3
from avi_orch.learners.td3_nets import (
    Actor,
    ReplayBuffer,
    RunningNormalizer,
    TwinCritic,
    _Backprop,
    adam_step,
    shift_scale,
    standardised,
)

# Upper bounds (far above any sane setting; the memory estimate checks what the accepted values allocate).
MAX_BUFFER = 100_000_000
MAX_BATCH = 1_000_000
MAX_STEPS = 100_000_000
MAX_EVERY = 1_000_000


@dataclass(frozen=True)
class TD3Config:
    hidden: tuple[int, int] = setting((300, 300), "Actor: obs → h0 → h1 → actions (tanh × bound); critics (two): "
                                                  "obs → h0, concat action → h1 → 1.", gt=0, le=MAX_WIDTH, length=2)
    actor_lr: float = setting(1e-4, "Actor Adam learning rate.", gt=0)
    critic_lr: float = setting(1e-3, "Critics' Adam learning rate.", gt=0)
    gamma: float = setting(0.95, "TD discount (the ADP's stays `env.gamma`).", gt=0, lt=1)
    tau: float = setting(0.005, "Soft target update rate.", gt=0, le=1)
    target_every: int = setting(2, "[code] Train steps between target updates.", gt=0, le=MAX_EVERY)
    actor_every: int = setting(1, "[code] Train steps between actor updates (the TD3 paper's delay is 2).", gt=0,
                               le=MAX_EVERY)
    target_noise: float = setting(0.2, "Target policy smoothing noise, raw action units (the code).", ge=0)
    target_noise_clip: float = setting(0.5, "Clip of the smoothing noise, raw action units.", ge=0)
    exploration_std: float = setting(3.0, "Gaussian exploration in raw action units (0.1 × the ant's bound 30).",
                                     gt=0)
    batch_size: int = setting(100, "Minibatch size (at most `buffer_size`).", gt=0, le=MAX_BATCH)
    buffer_size: int = setting(200_000, "Replay capacity; the buffer carries over across rounds (npz).", gt=0,
                               le=MAX_BUFFER)
    train_every: int = setting(1, "[code] Counted env steps per train step (the paper: 2; at most `steps`).", gt=0,
                               le=MAX_EVERY)
    steps: int = setting(100_000, "Counted env steps per option per round (whole episodes, as the code).", gt=0,
                         le=MAX_STEPS)
    warmup: int = setting(500, "First round only: uncounted steps of the noisy initial policy, no updates.", ge=0,
                          le=MAX_STEPS)
    timeout_terminal: bool = setting(False, "true: a timeout ends the TD target, the reference's Q17.")
    observation_normalization: str = setting(
        "none", "none: the raw observation (the reference); running: each dimension standardised by the "
                "running mean and variance of the observations trained on, clipped at ±10 (RunningNormalizer).",
        choices=("none", "running"))
    engine: str = setting("torch", "torch: the update in torch (hand-written gradients; best for wide networks, "
                                   "the ant's 300-300); compiled: the whole update as one numba kernel "
                                   "(td3_kernels: for small networks such as the rooms' 30-30, several times "
                                   "faster; its random draws come from the learner's numpy RNG).",
                          choices=("torch", "compiled"))
    push_penalty: float = setting(10.0, "AntPush only: subtracted from the reward while the block's y "
                                        "displacement exceeds 0.01 past the walls (§3.2; "
                                        "`env.push_block_size`).", ge=0)

    def check(self) -> str | None:
        if self.engine == "compiled" and self.observation_normalization != "none":
            return ('engine: "compiled" trains on raw observations; set learner.observation_normalization = '
                    '"none" or learner.engine = "torch"')
        if self.train_every > self.steps:  # a round's step counter starts at 0: it would never reach a train step
            return (f"train_every: must be <= learner.steps ({self.steps}) (got {self.train_every}); a round of "
                    "fewer counted steps never trains")
        return replay_check(self.batch_size, self.buffer_size)

    def memory(self, spaces: Spaces) -> list[Need]:
        """The big arrays of one train job (bytes): the networks with their optimiser state, the replay
        buffer and a minibatch."""
        return td3_memory(self, self.hidden, spaces.obs, spaces.act, (300, 300))


def replay_check(batch_size: int, buffer_size: int) -> str | None:
    """A minibatch must fit in the replay buffer: training starts once the buffer holds ``batch_size``
    transitions, so a bigger batch would run every round to the end without one update."""
    if batch_size > buffer_size:
        return (f"batch_size: must be <= learner.buffer_size ({buffer_size}) (got {batch_size}); training "
                "waits for a full batch in the buffer, so it would never start")
    return None


def td3_memory(cfg: Any, hidden: tuple[int, int], obs: int, act: int, default_hidden: tuple[int, int],
               replay_row: int | None = None) -> list[Need]:
    """The big arrays of a ``TD3`` agent with ``cfg``'s ``batch_size`` and ``buffer_size`` (bytes, float32):
    each parameter with its target copy, gradient, Adam's two moments and the copies ``state()`` saves;
    the replay ring (``replay_row`` bytes a transition) and the copy ``replay()`` or ``load`` makes beside
    it; a minibatch with both critics' activations and their gradients."""
    def params(h0: int, h1: int) -> int:
        actor = network_size((obs, h0, h1, act))
        return actor + 2 * (obs * h0 + h0 + (h0 + act) * h1 + h1 + h1 + 1)

    row = (2 * obs + act + 2) * 4 if replay_row is None else replay_row
    nets = ("learner.hidden", list(hidden), params(*hidden) / params(*default_hidden))
    batch = factor(cfg, "batch_size", "learner.")
    return [need(7 * 4 * params(*hidden), nets),
            need(2 * cfg.buffer_size * row, factor(cfg, "buffer_size", "learner.")),
            need(cfg.batch_size * (row + 12 * 4 * sum(hidden)), batch, nets)]


class TD3:
    def __init__(self, obs_dim: int, act_dim: int, bound: np.ndarray, config: TD3Config, seed: int) -> None:
        self.config, self.bound = config, np.asarray(bound, dtype=float)
        bound_t = self.bound_t = torch.as_tensor(self.bound, dtype=torch.float32)
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.actor = Actor(obs_dim, act_dim, config.hidden, bound_t)
        self.critics = TwinCritic(obs_dim, act_dim, config.hidden)
        self.actor_target = Actor(obs_dim, act_dim, config.hidden, bound_t)
        self.critics_target = TwinCritic(obs_dim, act_dim, config.hidden)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critics_target.load_state_dict(self.critics.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=config.critic_lr, fused=True)
        self.buffer = ReplayBuffer(obs_dim, act_dim, config.buffer_size)
        self.train_steps = 0
        self._backprop = _Backprop(self.actor, self.critics)
        self.normalizer = RunningNormalizer(obs_dim) if config.observation_normalization == "running" else None
        self.compiled = CompiledTD3(self) if config.engine == "compiled" else None

    def reload(self) -> None:
        """After the torch networks were changed in place (a custom initialisation): copy them into the
        compiled engine."""
        if self.compiled is not None:
            self.compiled.pull()

    def remember(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray, done: bool) -> None:
        """One transition into the replay buffer; its observation into the normaliser's statistics."""
        if self.normalizer is not None:
            self.normalizer.update(obs)
        self.buffer.add(obs, act, rew, next_obs, done)

    def _sample(self) -> tuple[torch.Tensor, ...]:
        """A minibatch, its observations standardised with the current statistics (when normalising)."""
        obs, act, rew, next_obs, done = self.buffer.sample(self.config.batch_size, self.rng)
        if self.normalizer is not None:
            obs, next_obs = self.normalizer(obs), self.normalizer(next_obs)
        return obs, act, rew, next_obs, done

    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        if self.compiled is not None:
            a = self.compiled.policy(obs[None])[0].astype(float)
            if explore:
                a = a + self.rng.normal(0.0, self.config.exploration_std, size=a.shape)
            return np.clip(a, -self.bound, self.bound)
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            a = self.actor(x if self.normalizer is None else self.normalizer(x)).numpy()
        if explore:
            a = a + self.rng.normal(0.0, self.config.exploration_std, size=a.shape)
        return np.clip(a, -self.bound, self.bound)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """The current actor's deterministic actions for a batch of (unnormalised) observations."""
        if self.compiled is not None:
            if len(obs) <= 64:  # a few rows: the compiled forward; more: torch's matmuls are faster
                return self.compiled.policy(obs)
            self.compiled.push_actor()
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32)
            return self.actor(x if self.normalizer is None else self.normalizer(x)).numpy()

    def update(self) -> dict[str, float]:
        """One TD3 train step with hand-written gradients (``_Backprop``): the same losses, targets and
        Adam steps as ``update_autograd``, without building a graph; equal to it up to float rounding
        (tested). With ``engine = "compiled"``, the same step by ``td3_kernels`` (also tested)."""
        if self.compiled is not None:
            if type(self.buffer) is ReplayBuffer:  # the kernel draws the minibatch itself
                loss, q, actor_loss = self.compiled.train(1)
            else:  # a buffer with its own sampling (HIRO's relabelling)
                loss, q, actor_loss = self.compiled.train_batch(tuple(t.numpy() for t in self._sample()))
            return {"critic_loss": loss, "q": q} | ({} if np.isnan(actor_loss) else {"actor_loss": actor_loss})
        cfg = self.config
        obs, act, rew, next_obs, done = self._sample()
        with torch.no_grad():
            target = self._td_target(rew, next_obs, done, act)
            out = self._backprop.critic_grads(obs, act, target)
            adam_step(self.critic_opt)
            self.train_steps += 1
            if self.train_steps % cfg.actor_every == 0:
                out["actor_loss"] = self._backprop.actor_grads(obs)
                adam_step(self.actor_opt)
            if self.train_steps % cfg.target_every == 0:
                torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
        return out

    def _td_target(self, rew: torch.Tensor, next_obs: torch.Tensor, done: torch.Tensor,
                   act: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        noise = (torch.randn_like(act) * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        next_act = torch.clamp(self.actor_target(next_obs) + noise, -self.bound_t, self.bound_t)
        target_q = self.critics_target(next_obs, next_act).amin(0)
        return rew + cfg.gamma * (1.0 - done) * target_q  # done: see timeout_terminal (Q17)

    def update_autograd(self) -> dict[str, float]:
        """The same train step by autograd: the reference for ``update``'s gradients (tests, benchmarks)."""
        cfg = self.config
        obs, act, rew, next_obs, done = self._sample()
        with torch.no_grad():
            target = self._td_target(rew, next_obs, done, act)
        q = self.critics(obs, act)
        # the sum of both critics' mean Huber losses
        critic_loss = nn.functional.huber_loss(q, target.expand_as(q), reduction="sum") / q.shape[1]
        self.critic_opt.zero_grad(set_to_none=False)
        critic_loss.backward()
        self.critic_opt.step()
        out = {"critic_loss": float(critic_loss.detach()), "q": float(q[0].detach().mean())}
        self.train_steps += 1
        if self.train_steps % cfg.actor_every == 0:
            self.critics.requires_grad_(False)  # the actor's loss needs no critic weight gradients
            actor_loss = -self.critics.first(obs, self.actor(obs)).mean()
            self.actor_opt.zero_grad(set_to_none=False)
            actor_loss.backward()
            self.actor_opt.step()
            self.critics.requires_grad_(True)
            out["actor_loss"] = float(actor_loss.detach())
        if self.train_steps % cfg.target_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._online_params, cfg.tau)
        return out

    @property
    def _online_params(self) -> list[torch.Tensor]:
        return [*self.actor.parameters(), *self.critics.parameters()]

    @property
    def _target_params(self) -> list[torch.Tensor]:
        return [*self.actor_target.parameters(), *self.critics_target.parameters()]

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, object]:
        """Networks, targets, optimisers, counters and RNGs as tensors (``torch.load(weights_only=True)``).

        The replay buffer is separate (``replay``): plain arrays, stored as npz.
        """
        if self.compiled is not None:
            self.compiled.push()
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(), "critics_target": self.critics_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "train_steps": self.train_steps, "rng": json.dumps(self.rng.bit_generator.state),
            "torch_rng": torch.get_rng_state(),
        } | ({} if self.normalizer is None else {"normalizer": self.normalizer.state()})

    def replay(self) -> dict[str, np.ndarray]:
        return self.buffer.state()

    def load_state(self, state: dict[str, object], replay: dict[str, np.ndarray] | None = None,
                   rngs: bool = True) -> None:
        """Restore ``state()`` (and a ``replay()``); ``rngs=False`` keeps this learner's own RNG streams."""
        self.actor.load_state_dict(state["actor"])
        self.critics.load_state_dict(state["critics"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critics_target.load_state_dict(state["critics_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.train_steps = int(state["train_steps"])
        if self.normalizer is not None and "normalizer" in state:
            self.normalizer.load(state["normalizer"])
        if rngs:
            self.rng.bit_generator.state = json.loads(state["rng"])
            torch.set_rng_state(state["torch_rng"])
        if replay is not None:
            self.buffer.load(replay)
        self.reload()


@dataclass
class TD3Progress:
    """Counters of one ``train_td3`` call; with the learner's state, enough to resume it bit-identically."""

    steps: int = 0  # counted env steps
    warmup_done: int = 0
    episodes: int = 0
    successes: deque[bool] = field(default_factory=lambda: deque(maxlen=20))  # recent training episodes
    history: list[dict[str, float]] = field(default_factory=list)  # one statistics row per episode

    @property
    def recent_success(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    def recent_means(self, n: int = 20) -> dict[str, float | None]:
        """Mean final distance to the target and critic loss of the last ``n`` episodes (progress reports)."""
        recent = self.history[-n:]
        losses = [h["critic_loss"] for h in recent if np.isfinite(h["critic_loss"])]
        return {"distance": float(np.mean([h["distance"] for h in recent])) if recent else None,
                "critic_loss": float(np.mean(losses)) if losses else None}


def train_td3(agent: TD3, env: EdgeMDP, sample_starts: StartSampler, progress: TD3Progress, warmup: int,
              total: int, on_episode: Callable[[TD3Progress], None] | None = None,
              stop: StopRule | None = None) -> TD3Progress:
    """Run whole episodes of the edge MDP until ``total`` counted steps, one update per counted step.

    The first ``warmup`` steps (first round only) fill the buffer with the noisy initial policy and
    are neither trained on nor counted; every ``train_every`` counted steps get one update (1: the
    code). ``on_episode`` is called after every episode (checkpoints, progress reports); the loop
    only stops between episodes, so a checkpoint there resumes exactly. With ``stop``, the loop also
    ends (after the warm-up) once the last episodes meet the rule.
    """
    cfg, rng = agent.config, agent.rng
    while progress.warmup_done < warmup or (progress.steps < total and not _stopped(stop, progress)):
        state = env.reset(sample_starts(1, rng), rng)
        obs = env.observe(state, 0)[0]
        success, ret, length, losses = False, 0.0, 0, []
        for t in range(1, env.max_steps + 2):  # at most max_steps + 1 steps (facts §3.2, §6.1)
            act = agent.act(obs, explore=True)
            state, crashed = env.step(state, act[None])
            next_obs = env.observe(state, t)[0]
            region = env.region(next_obs)
            terminated = crashed or (region >= 0 and region != env.source)
            timeout = not terminated and t > env.max_steps
            done = terminated or (timeout and cfg.timeout_terminal)
            reward = env.reward(next_obs)
            agent.remember(obs, act, reward, next_obs, done)
            ret, length = ret + reward, t
            if progress.warmup_done < warmup:
                progress.warmup_done += 1
            else:
                progress.steps += 1
                if len(agent.buffer) >= cfg.batch_size and progress.steps % cfg.train_every == 0:
                    losses.append(agent.update())
            obs = next_obs
            if terminated or timeout:
                success = not crashed and region == env.target
                break
        progress.episodes += 1
        progress.successes.append(success)
        progress.history.append({"episode": progress.episodes, "steps": progress.steps, "length": length,
                                 "return": ret, "success": float(success),
                                 "distance": env.distance(obs),
                                 **_means(losses)})
        if on_episode is not None:
            on_episode(progress)
    return progress


def _stopped(stop: StopRule | None, progress: TD3Progress) -> bool:
    if stop is None:
        return False
    return stop.reached(np.array([h["success"] for h in progress.history[-stop.window:]]))


def _means(losses: list[dict[str, float]]) -> dict[str, float]:
    keys = ("critic_loss", "actor_loss", "q")
    return {k: float(np.mean([x[k] for x in losses if k in x])) if losses else float("nan") for k in keys}


class TD3Learner(Learner):
    """TD3 options (facts §3.4): actor, critics, targets, optimisers and the replay buffer carry
    over from round to round (the buffer as an npz companion, ``replay``). A checkpoint (learner and
    buffer, each whole, tagged with the step) is written between episodes every
    ``checkpoint_steps`` counted steps."""

    name = "td3"
    budget = "steps"
    config = TD3Config
    carried = ("replay",)
    prunable = ("replay",)

    def train(self, job: TrainJob) -> TrainOutput:
        cfg: TD3Config = job.config
        problem = job.problem
        agent = TD3(problem.obs_dim, problem.act_dim, problem.action_scale, cfg, int(job.seed.generate_state(1)[0]))
        first_round = job.previous is None
        progress = self._restore(job, agent)
        resumed_from = None if progress is None else progress.steps
        if progress is None:
            progress = TD3Progress()
            if not first_round:  # the learner and its buffer carry over; this job's RNG streams are its own
                agent.load_state(job.previous, job.carried["replay"], rngs=False)
        env = problem.edge_env(job.source, job.target, cfg.push_penalty)
        last_checkpoint = progress.steps

        def on_episode(p: TD3Progress) -> None:
            nonlocal last_checkpoint
            saved = job.checkpoint_steps > 0 and p.steps - last_checkpoint >= job.checkpoint_steps \
                and p.steps < cfg.steps
            if saved:
                self._save(job, agent, p)
                last_checkpoint = p.steps
            job.report(lambda: {"unit": "steps", "done": p.steps, "total": cfg.steps, "episodes": p.episodes,
                                "success": p.recent_success, **p.recent_means()}, saved)

        train_td3(agent, env, job.starts, progress, cfg.warmup if first_round else 0, cfg.steps, on_episode,
                  job.stop)
        meta: dict[str, Any] = {"samples": progress.steps, "used": progress.steps,
                                "stopped_early": progress.steps < cfg.steps, "episodes": progress.episodes,
                                "recent_success": progress.recent_success, "warmup": progress.warmup_done,
                                "buffer": len(agent.buffer), "train_steps": agent.train_steps}
        if resumed_from is not None:
            meta["resumed_from_step"] = resumed_from
        return TrainOutput(agent.state(), meta, pd.DataFrame(progress.history), {"replay": agent.replay()})

    def actor(self, state: dict[str, Any], problem: Problem) -> PolicyActor:
        """The deterministic actor (clipped to the action bound), batched over observations."""
        sd = state["actor"]
        hidden = (sd["net.0.weight"].shape[0], sd["net.2.weight"].shape[0])
        bound = problem.action_scale
        net = Actor(sd["net.0.weight"].shape[1], sd["net.4.weight"].shape[0], hidden,
                    torch.as_tensor(bound, dtype=torch.float32))
        net.load_state_dict(sd)
        net.eval()

        stats = state.get("normalizer")
        if stats is not None:  # the statistics the option was trained with, fixed from now on
            stats = shift_scale(int(stats["count"]), stats["mean"].numpy(), stats["m2"].numpy())

        def act(obs: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
            with torch.no_grad():
                x = torch.as_tensor(obs, dtype=torch.float32)
                a = net(x if stats is None else standardised(x, *stats)).numpy()
            return np.clip(a, -bound, bound).astype(float)

        return act

    # ------------------------------------------------------------------ checkpoints
    @staticmethod
    def _save(job: TrainJob, agent: TD3, progress: TD3Progress) -> None:
        """Learner (torch) and buffer (npz), each whole; the buffer first, both tagged with the step."""
        pt, npz = job.checkpoint_files(".pt", ".replay.npz")
        tag = {"steps": progress.steps, "warmup_done": progress.warmup_done, "episodes": progress.episodes,
               "successes": [bool(x) for x in progress.successes], "history": progress.history}
        save_atomically(npz, lambda f: np.savez(f, **agent.replay(), steps=np.array(progress.steps),
                                                episodes=np.array(progress.episodes)))
        save_atomically(pt, lambda f: torch.save(agent.state() | {"progress": json.dumps(tag)}, f))

    @staticmethod
    def _restore(job: TrainJob, agent: TD3) -> TD3Progress | None:
        """The job's checkpoint when both halves exist and belong together; else None."""
        if job.checkpoint is None:
            return None
        pt, npz = job.checkpoint_files(".pt", ".replay.npz")
        if not npz.exists():
            return None
        state = load_checkpoint(pt)
        if state is None:
            return None
        try:
            tag = json.loads(state.pop("progress"))
            replay = load_arrays(npz)
            if replay is None:  # failed its checksum (and is gone): the pair is of no use
                pt.unlink(missing_ok=True)
                return None
            if int(replay.pop("steps")) != tag["steps"] or int(replay.pop("episodes")) != tag["episodes"]:
                return None  # killed between writing the two halves: the pair does not match
            agent.load_state(state, replay)
        except Exception:  # a damaged checkpoint only costs the work since the job started
            pt.unlink(missing_ok=True)
            npz.unlink(missing_ok=True)
            return None
        return TD3Progress(tag["steps"], tag["warmup_done"], tag["episodes"], deque(tag["successes"], maxlen=20),
                           tag["history"])
