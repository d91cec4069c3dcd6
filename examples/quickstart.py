"""avi-orch from Python, top to bottom: define a task, run it, plot its curve, act with its policy and
film it. No ``if __name__ == "__main__"`` guard is needed. Run it from the checkout:

    .venv/bin/python examples/quickstart.py      # about a minute on 2 cores; writes under examples/out/
"""

from pathlib import Path

import numpy as np

import avi_orch
from avi_orch.figures import plot_curves
from avi_orch.video import episode_frames, write_video

out = Path("examples/out")
out.mkdir(parents=True, exist_ok=True)

# 1. A task as data: the 2x2 rooms, one region per door, ARS options (every field: docs/TASKS.md).
task = avi_orch.Task.from_dict({
    "name": "quickstart-four-rooms",
    "seed": 0,
    "env": {"kind": "rooms", "layout": "four-rooms", "horizon": 150, "option_horizon": 20},
    "regions": {"kind": "doorways", "initial": "door(0,0)-(0,1)", "goal": "door(1,0)-(1,1)"},
    "learner": {"kind": "ars", "iterations": 60, "directions": 30, "top": 15},
    "avi": {"rounds": 3},
    "evaluation": {"episodes": 200},
})
task = task.replace(**{"avi.rounds": 4})  # the CLI's --set names

# 2. Run it (again: it resumes, and finished jobs are store lookups).
run = avi_orch.run(task, store=out / "store", workers=2, tensorboard=out / "tensorboard")
print(run.evaluations[["iteration", "samples", "success_rate", "discounted_return"]].to_string(index=False))

# 3. The learning curve, from the store.
plot_curves(run.store, [run.name], out / "curve.png")

# 4. The last round's hierarchical policy, acting in the Gymnasium env.
policy = run.policy()
env = policy.make_env()
reached = []
for episode in range(20):
    obs, _ = env.reset(seed=episode)
    policy.reset()
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
    reached.append(reward == 1.0)
print(f"plan {' -> '.join(policy.path)}: goal reached in {int(np.sum(reached))}/20 env episodes")

# 5. A video of two episodes, with the plan drawn.
frames, successes = episode_frames(policy, episodes=2)
write_video(frames, out / "policy.gif", fps=10)
print(f"wrote {out / 'curve.png'}, {out / 'policy.gif'} ({len(frames)} frames) and TensorBoard scalars "
      f"under {out / 'tensorboard'}")
