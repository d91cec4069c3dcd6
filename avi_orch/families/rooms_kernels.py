"""Compiled rooms rollouts (numba): the tanh-MLP policy and the move test fused into one kernel.

``RoomsProblem.option_rollouts`` calls ``option_rollouts`` here when its engine is ``"compiled"``
(the default) and the actor is a batch of tanh MLPs (``TanhMLP``: ARS's perturbations, a trained
option). Each rollout runs to its end in a scalar loop: no per-step numpy calls, no work on finished
rollouts. Everything but the policy's arithmetic is the numpy engine's, operation for operation
(the move test, region lookup, closest approach, the visited states' order). The policy's dot
products sum in order here where numpy's BLAS sums in blocks, and ``tanh``/``cos``/``sin`` come from
libm rather than numpy's SIMD loops, so actions can differ from the numpy engine in their last bits;
``engine = "numpy"`` keeps the reference arithmetic (docs/TASKS.md, docs/FIDELITY.md D10).
"""

from __future__ import annotations

import math
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit

from avi_orch.compiled import call

if TYPE_CHECKING:
    from avi_orch.envs.rooms import RoomsGeometry
    from avi_orch.families.base import TanhMLP
    from avi_orch.regions import RegionSet


@njit(cache=True, nogil=True)
def _legal(s0: float, s1: float, inv_partition: float, partition: float, room: float, door_lo: float,
           door_hi: float, door_down: np.ndarray, door_right: np.ndarray) -> bool:
    """``RoomsGeometry._legal`` for one point."""
    c0 = math.floor(s0 * inv_partition)
    c1 = math.floor(s1 * inv_partition)
    rows, cols = door_down.shape
    if not (s0 >= 0 and s1 >= 0 and c0 < rows and c1 < cols):  # also False for NaN
        return False
    p0 = s0 - partition * c0
    p1 = s1 - partition * c1
    a, b = int(c0), int(c1)
    if p0 <= room and p1 <= room:
        return True
    if p0 > room and p1 >= door_lo and p1 <= door_hi and door_down[a, b]:
        return True
    return p1 > room and p0 >= door_lo and p0 <= door_hi and door_right[a, b]


@njit(cache=True, nogil=True)
def _blocked(x0: float, x1: float, y0: float, y1: float, inv_partition: float, partition: float, room: float,
             door_lo: float, door_hi: float, door_down: np.ndarray, door_right: np.ndarray,
             obstacles: np.ndarray) -> bool:
    """``RoomsGeometry.blocked`` for the move x → y (facts §1.7)."""
    if not _legal(y0, y1, inv_partition, partition, room, door_lo, door_hi, door_down, door_right):
        return True
    for k in range(obstacles.shape[0]):
        if (y0 >= obstacles[k, 0, 0] and y0 <= obstacles[k, 1, 0]
                and y1 >= obstacles[k, 0, 1] and y1 <= obstacles[k, 1, 1]):
            return True
    xc0, xc1 = math.floor(x0 * inv_partition), math.floor(x1 * inv_partition)
    yc0, yc1 = math.floor(y0 * inv_partition), math.floor(y1 * inv_partition)
    xr0, xr1 = x0 - partition * xc0, x1 - partition * xc1
    yr0, yr1 = y0 - partition * yc0, y1 - partition * yc1
    room1 = xr0 <= room and xr1 <= room
    room2 = yr0 <= room and yr1 <= room
    if room1 == room2:
        return False
    # one end point r lies in a room, the other d in a door band: cross the wall face through the opening
    if room1:
        r0, r1, d0, d1, rc0, rc1, dc0, dc1, axis0 = x0, x1, y0, y1, xc0, xc1, yc0, yc1, yr0 > room
    else:
        r0, r1, d0, d1, rc0, rc1, dc0, dc1, axis0 = y0, y1, x0, x1, yc0, yc1, xc0, xc1, xr0 > room
    if axis0:
        r_on, r_off, d_on, d_off, rc_on, dc_on, dc_off = r0, r1, d0, d1, rc0, dc0, dc1
    else:
        r_on, r_off, d_on, d_off, rc_on, dc_on, dc_off = r1, r0, d1, d0, rc1, dc1, dc0
    same = rc_on == dc_on
    face = partition * (dc_on if same else dc_on + 1) + (room if same else 0.0)
    dr = d_on - r_on
    t = (face - r_on) / (1.0 if dr == 0 else dr)
    cross = r_off + t * (d_off - r_off)
    offset = cross - partition * dc_off
    return not (offset >= door_lo and offset <= door_hi)


@njit(cache=True, nogil=True)
def _locate(s0: float, s1: float, low_p: np.ndarray, high_p: np.ndarray, priority: np.ndarray) -> int:
    """``RegionSet.locate`` for one point: the first box in priority order, or -1."""
    for k in range(low_p.shape[0]):
        if s0 >= low_p[k, 0] and s0 <= high_p[k, 0] and s1 >= low_p[k, 1] and s1 <= high_p[k, 1]:
            return priority[k]
    return -1


@cache
def _rollout_kernel(sizes: tuple[int, ...]) -> Any:
    """The option-rollout kernel for tanh MLPs of layer widths ``sizes``. The widths are constants of the
    compiled code (numba keys its on-disk cache by them): fixed trip counts make the policy about 1.5×
    faster than widths read at run time. The policy is written inline: a closure that called another
    compiled closure would miss numba's cache in every new process, and the results go to arrays the
    caller allocates: a cached closure that returned arrays failed to box them once a second shape
    had been compiled in the process (numba 0.68: "NRT_adapt_ndarray_to_python: descr is NULL")."""
    n_layers, width = len(sizes) - 1, max(sizes)

    @njit(cache=True, nogil=True)
    def rollouts(params: np.ndarray, obs_mean: np.ndarray, obs_std: np.ndarray, action_scale: np.ndarray,
                 starts: np.ndarray, moves: int, source: int, target_c0: float, target_c1: float,
                 inv_partition: float, partition: float, room: float, door_lo: float, door_hi: float,
                 door_down: np.ndarray, door_right: np.ndarray, obstacles: np.ndarray, low_p: np.ndarray,
                 high_p: np.ndarray, priority: np.ndarray, trail: np.ndarray, on_trail: np.ndarray,
                 include_final: bool, final: np.ndarray, steps: np.ndarray, final_region: np.ndarray,
                 crashed: np.ndarray, closest: np.ndarray) -> None:
        b = starts.shape[0]
        x, h, action = np.empty(width), np.empty(width), np.empty(2)
        keep = trail.shape[0] > 0
        for r in range(b):  # rollouts are independent: each runs to its end, finished ones cost nothing
            p = params[0] if params.shape[0] == 1 else params[r]
            s0, s1 = starts[r, 0], starts[r, 1]
            best = -np.inf
            region = -1
            for t in range(moves):
                d0, d1 = s0 - target_c0, s1 - target_c1
                best = max(best, -math.sqrt(d0 * d0 + d1 * d1))
                if keep:
                    trail[t, r, 0], trail[t, r, 1] = s0, s1
                    on_trail[t, r] = True
                # the policy: x ← relu(W x + b) per hidden layer, tanh on the last (TanhMLP's layout)
                x[0] = (s0 - obs_mean[0]) / obs_std[0]
                x[1] = (s1 - obs_mean[1]) / obs_std[1]
                k = 0
                for layer in range(n_layers):
                    fan_in, fan_out = sizes[layer], sizes[layer + 1]
                    # output j sums x[i] W[j, i] over i, in order (W's row j is contiguous), four outputs at a
                    # time: four independent sums instead of one chain of dependent multiply-adds
                    j = 0
                    while j + 4 <= fan_out:
                        r0 = k + j * fan_in
                        r1, r2, r3 = r0 + fan_in, r0 + 2 * fan_in, r0 + 3 * fan_in
                        a0 = a1 = a2 = a3 = 0.0
                        for i in range(fan_in):
                            xi = x[i]
                            a0 += xi * p[r0 + i]
                            a1 += xi * p[r1 + i]
                            a2 += xi * p[r2 + i]
                            a3 += xi * p[r3 + i]
                        h[j], h[j + 1], h[j + 2], h[j + 3] = a0, a1, a2, a3
                        j += 4
                    for o in range(j, fan_out):
                        acc, row = 0.0, k + o * fan_in
                        for i in range(fan_in):
                            acc += x[i] * p[row + i]
                        h[o] = acc
                    k += fan_in * fan_out
                    if layer == n_layers - 1:
                        for j in range(fan_out):
                            action[j] = math.tanh(h[j] + p[k + j]) * action_scale[j]
                    else:
                        for j in range(fan_out):
                            u = h[j] + p[k + j]
                            x[j] = 0.0 if u < 0.0 else u  # np.maximum(u, 0.0), NaN kept
                    k += fan_out
                v = action[0]
                if v < -1.0:  # np.clip(v, -1, 1); NaN passes through
                    v = -1.0
                elif v > 1.0:
                    v = 1.0
                theta = action[1]
                y0 = s0 + v * math.cos(theta)
                y1 = s1 + v * math.sin(theta)
                hit = _blocked(s0, s1, y0, y1, inv_partition, partition, room, door_lo, door_hi, door_down,
                               door_right, obstacles)
                s0, s1 = y0, y1
                region = _locate(s0, s1, low_p, high_p, priority)
                steps[r] += 1
                if hit:
                    crashed[r] = True
                    break
                if region != source and region != -1:
                    break
            if include_final:
                d0, d1 = s0 - target_c0, s1 - target_c1
                best = max(best, -math.sqrt(d0 * d0 + d1 * d1))
            final[r, 0], final[r, 1] = s0, s1
            final_region[r] = -1 if crashed[r] else region
            closest[r] = best

    return rollouts


def option_rollouts(geometry: RoomsGeometry, regions: RegionSet, mlp: TanhMLP, source: int, target: int,
                    starts: np.ndarray, moves: int, keep_visited: bool, include_final: bool
                    ) -> tuple[np.ndarray, ...]:
    """The numpy engine's ``option_rollouts`` results: (final states, steps, final region, crashed,
    closest, visited), visited in the numpy engine's order (time-major, live rollouts only)."""
    b = len(starts)
    trail = np.empty((moves, b, 2) if keep_visited else (0, b, 2))
    on_trail = np.zeros(trail.shape[:2], dtype=np.bool_)
    centre = regions.centres[target]
    obstacles = geometry.obstacles if len(geometry.obstacles) else np.zeros((0, 2, 2))
    final, steps, final_region = np.empty((b, 2)), np.zeros(b, np.int64), np.empty(b, np.int64)
    crashed, closest = np.zeros(b, np.bool_), np.full(b, -np.inf)
    kernel = _rollout_kernel(tuple(int(n) for n in mlp.sizes))
    call(kernel,
        np.ascontiguousarray(mlp.params, dtype=np.float64), mlp.obs_mean, mlp.obs_std, mlp.action_scale,
        np.ascontiguousarray(starts, dtype=np.float64), moves, source, float(centre[0]), float(centre[1]),
        1.0 / geometry.partition, float(geometry.partition), float(geometry.room), float(geometry.door_lo),
        float(geometry.door_hi), geometry.door_down, geometry.door_right, obstacles,
        np.ascontiguousarray(regions._low_p), np.ascontiguousarray(regions._high_p),
        regions.priority.astype(np.int64), trail, on_trail, include_final, final, steps, final_region, crashed,
        closest, uses=(_legal, _blocked, _locate))
    visited = trail[on_trail] if keep_visited else np.empty((0, 2))
    return final, steps, final_region, crashed, closest, visited


@cache
def _product_kernel(sizes: tuple[int, ...], n_choices: int) -> Any:
    """SpectRL's product rollouts (``baselines.spectrl.product_rollouts``) for monitor-state networks of
    widths ``sizes`` and ``n_choices`` transition outputs: the final task and its monitor, each rollout
    to its end. The same arithmetic as the numpy version but the policy's (summed in order, libm's
    tanh/cos/sin), as for ``_rollout_kernel``; compiled and cached the same way."""
    n_layers, width = len(sizes) - 1, max(sizes)
    net = sum(sizes[i] * sizes[i + 1] + sizes[i + 1] for i in range(n_layers))

    @njit(cache=True, nogil=True)
    def rollouts(params: np.ndarray, obs_mean: np.ndarray, obs_std: np.ndarray, action_scale: np.ndarray,
                 starts: np.ndarray, moves: int, goal: int, goals: np.ndarray, children: np.ndarray,
                 depth: np.ndarray, err: float, bound: float, greedy: bool, inv_partition: float,
                 partition: float, room: float, door_lo: float, door_hi: float, door_down: np.ndarray,
                 door_right: np.ndarray, obstacles: np.ndarray, low_p: np.ndarray, high_p: np.ndarray,
                 priority: np.ndarray, trail: np.ndarray, on_trail: np.ndarray, visit_rows: int,
                 objective: np.ndarray, satisfied: np.ndarray, reached: np.ndarray, crashed: np.ndarray,
                 steps: np.ndarray) -> None:
        b = starts.shape[0]
        max_depth = depth.max()
        kids = children.shape[1]
        x, h, out = np.empty(width), np.empty(width), np.empty(sizes[-1])
        keep = trail.shape[0] > 0
        for r in range(b):
            p = params[0] if params.shape[0] == 1 else params[r]
            s0, s1 = starts[r, 0], starts[r, 1]
            q, reg, best = 0, err, -np.inf
            region = _locate(s0, s1, low_p, high_p, priority)
            over, tail = False, 0
            while True:  # the episode's moves, then 2 monitor steps on its repeated final state (no move)
                if over:
                    if tail == 2:
                        break
                    tail += 1
                elif keep and r < visit_rows:
                    t = steps[r]
                    trail[t, r, 0], trail[t, r, 1], trail[t, r, 2] = s0, s1, reg
                    on_trail[t, r] = True
                # the policy of monitor state q on (x, y, register)
                x[0] = (s0 - obs_mean[0]) / obs_std[0]
                x[1] = (s1 - obs_mean[1]) / obs_std[1]
                x[2] = (reg - obs_mean[2]) / obs_std[2]
                k = q * net
                for layer in range(n_layers):
                    fan_in, fan_out = sizes[layer], sizes[layer + 1]
                    # output j sums x[i] W[j, i] over i, in order (W's row j is contiguous), four outputs at a
                    # time: four independent sums instead of one chain of dependent multiply-adds
                    j = 0
                    while j + 4 <= fan_out:
                        r0 = k + j * fan_in
                        r1, r2, r3 = r0 + fan_in, r0 + 2 * fan_in, r0 + 3 * fan_in
                        a0 = a1 = a2 = a3 = 0.0
                        for i in range(fan_in):
                            xi = x[i]
                            a0 += xi * p[r0 + i]
                            a1 += xi * p[r1 + i]
                            a2 += xi * p[r2 + i]
                            a3 += xi * p[r3 + i]
                        h[j], h[j + 1], h[j + 2], h[j + 3] = a0, a1, a2, a3
                        j += 4
                    for o in range(j, fan_out):
                        acc, row = 0.0, k + o * fan_in
                        for i in range(fan_in):
                            acc += x[i] * p[row + i]
                        h[o] = acc
                    k += fan_in * fan_out
                    if layer == n_layers - 1:
                        for j in range(fan_out):
                            out[j] = math.tanh(h[j] + p[k + j]) * action_scale[j]
                    else:
                        for j in range(fan_out):
                            u = h[j] + p[k + j]
                            x[j] = 0.0 if u < 0.0 else u
                    k += fan_out
                # the monitor reads the state the action is taken in: its shaped value, then a transition
                n_out = 1
                value = -np.inf
                for c in range(kids):
                    child = children[q, c]
                    if child < 0:
                        break
                    n_out += 1
                    margin = err - max(abs(goals[child, 0] - s0), abs(goals[child, 1] - s1))
                    value = max(value, min(reg, margin))
                best = max(best, value + bound * (depth[q] - max_depth))
                first = 0
                if n_out > 1:
                    if greedy:
                        first = 1
                    else:
                        for c in range(1, n_out):
                            if out[2 + c] > out[2 + first]:
                                first = c
                for i in range(n_out):
                    cand = (first + i) % n_out
                    if cand == 0:
                        break
                    child = children[q, cand - 1]
                    margin = err - max(abs(goals[child, 0] - s0), abs(goals[child, 1] - s1))
                    if margin > 0:
                        q, reg, best = child, min(reg, margin), -np.inf
                        break
                if over:
                    continue
                v = out[0]
                if v < -1.0:
                    v = -1.0
                elif v > 1.0:
                    v = 1.0
                y0 = s0 + v * math.cos(out[1])
                y1 = s1 + v * math.sin(out[1])
                hit = _blocked(s0, s1, y0, y1, inv_partition, partition, room, door_lo, door_hi, door_down,
                               door_right, obstacles)
                s0, s1 = y0, y1
                new_region = _locate(s0, s1, low_p, high_p, priority)
                steps[r] += 1
                crashed[r] = hit
                reached[r] = not hit and new_region == goal and region != goal
                region = new_region
                over = hit or reached[r] or steps[r] == moves
            satisfied[r] = children[q, 0] < 0
            objective[r] = reg if satisfied[r] else best

    return rollouts


def product_rollouts(geometry: RoomsGeometry, regions: RegionSet, sizes: tuple[int, ...], params: np.ndarray,
                     obs_mean: np.ndarray, obs_std: np.ndarray, action_scale: np.ndarray, starts: np.ndarray,
                     moves: int, goals: np.ndarray, children: np.ndarray, depth: np.ndarray, err: float,
                     bound: float, greedy: bool, keep_visited: bool, visit_rows: int) -> tuple[np.ndarray, ...]:
    """(objective, satisfied, reached, crashed, steps, visited) of SpectRL's product rollouts, visited
    in the numpy version's order (time-major, live rollouts only)."""
    b = len(starts)
    trail = np.empty((moves, b, 3) if keep_visited else (0, b, 3))
    on_trail = np.zeros(trail.shape[:2], dtype=np.bool_)
    obstacles = geometry.obstacles if len(geometry.obstacles) else np.zeros((0, 2, 2))
    objective, satisfied = np.empty(b), np.zeros(b, np.bool_)
    reached, crashed, steps = np.zeros(b, np.bool_), np.zeros(b, np.bool_), np.zeros(b, np.int64)
    kernel = _product_kernel(tuple(int(n) for n in sizes), int(children.shape[1]) + 1)
    call(kernel,
         np.ascontiguousarray(params, dtype=np.float64), obs_mean, obs_std, action_scale,
         np.ascontiguousarray(starts, dtype=np.float64), moves, int(regions.goal),
         np.ascontiguousarray(goals, dtype=np.float64), np.ascontiguousarray(children, dtype=np.int64),
         np.ascontiguousarray(depth, dtype=np.int64), float(err), float(bound), bool(greedy),
         1.0 / geometry.partition, float(geometry.partition), float(geometry.room), float(geometry.door_lo),
         float(geometry.door_hi), geometry.door_down, geometry.door_right, obstacles,
         np.ascontiguousarray(regions._low_p), np.ascontiguousarray(regions._high_p),
         regions.priority.astype(np.int64), trail, on_trail, int(visit_rows), objective, satisfied, reached,
         crashed, steps, uses=(_legal, _blocked, _locate))
    visited = trail[on_trail] if keep_visited else np.empty((0, 3))
    return objective, satisfied, reached, crashed, steps, visited
