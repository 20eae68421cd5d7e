"""The loop's mechanics in JAX (:mod:`drifteval.scenario.loop` says what they model).

- :class:`LoopStatic` is what shapes the compiled program (hashable), :class:`LoopData` the
  numbers (traced leaves), both from :func:`loop_parts`.
- **The command queue** holds the last ``Q`` commands, each with the global plant step it acts
  from: ``act (Q,)``, the control step that computed it ``idx (Q,)``, its ramp ``us, ue (Q, 6)``.
  At plant step ``g`` the plant follows the newest command (highest ``idx``) already acting,
  along its ramp over one control period (held at ``ue`` after it); ``Q`` is large enough that
  the command dropped by a push can no longer be the one acting.
- **Random streams** (threefry, so a run's draws depend only on its loop seed and the control
  step ``k``): ``fold_in(key(seed), 0)`` then ``k`` for the sensor noise, ``1`` then ``k`` for
  the jitter.
- **Sensing** perturbs the single-track channels and rebuilds a consistent plant state from
  them (:func:`measure`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from drifteval._jax import jax, jnp
from drifteval.scenario.loop import CHANNELS, PLANT_STEP_S, LoopConfig
from drifteval.vehicle import double_track as dt
from drifteval.vehicle import single_track as st

N_CHANNELS = len(CHANNELS)
_CH = {name: i for i, name in enumerate(CHANNELS)}
_N_DRAWS = N_CHANNELS + 3  # every wheel speed draws its own
_BEFORE_START = -1.0e9  # activation step of the initial input's queue entries


class LoopStatic(NamedTuple):
    """What shapes a run's loop program: a command queue of ``queue`` entries (0: none, a
    command acts at once), the jitter's kind ("" for none), sensing on or off, actuator
    dynamics on or off, and the plant steps per control period."""

    queue: int
    jitter: str
    sensing: bool
    actuators: bool
    n_sub: int


class LoopData(NamedTuple):
    latency_steps: jax.Array  # ()
    jitter: jax.Array  # (4,) a, b, low, high of the jitter (seconds; high capped)
    noise: jax.Array  # (N_CHANNELS,) standard deviations, SI
    bias: jax.Array  # (N_CHANNELS,) offsets, SI
    seed: jax.Array  # () the loop seed, as a float (exact below 2^53)


class Queue(NamedTuple):
    act: jax.Array  # (Q,) global plant step from which the command acts
    idx: jax.Array  # (Q,) control step that computed it (initial input: negative)
    us: jax.Array  # (Q, 6)
    ue: jax.Array  # (Q, 6)


def queue_length(cfg: LoopConfig, n_sub: int) -> int:
    """Entries that keep every command that may still act: the commands of the last
    ``ceil(max delay / period)`` control steps, the one acting before them, and the new one."""
    if not cfg.has_timing:
        return 0
    delay_steps = int(round(cfg.max_delay_s / PLANT_STEP_S)) + 1  # jitter rounds to the step
    return int(math.ceil(delay_steps / n_sub)) + 2


def loop_parts(cfg: LoopConfig | None, ideal_actuators: bool,
               n_sub: int) -> tuple[LoopStatic, LoopData] | None:
    """The static and numeric parts of a run's loop, or None for the ideal loop (no latency,
    jitter or sensing error, ideal actuators: the closed loop's plain program)."""
    if (cfg is None or cfg.ideal) and ideal_actuators:
        return None
    if cfg is None:
        cfg = LoopConfig()
    jit = cfg.jitter
    static = LoopStatic(queue=queue_length(cfg, n_sub), jitter="" if jit is None else jit.kind,
                        sensing=cfg.has_sensing, actuators=not ideal_actuators,
                        n_sub=int(n_sub))
    noise, bias = np.zeros(N_CHANNELS), np.zeros(N_CHANNELS)
    for name, v in cfg.noise_si().items():
        noise[_CH[name]] = v
    for name, v in cfg.bias_si().items():
        bias[_CH[name]] = v
    jitter = np.zeros(4) if jit is None else np.array(
        [jit.a, jit.b, jit.low, min(jit.high, jit.support[1])])
    data = LoopData(np.asarray(float(cfg.latency_steps)), jitter, noise, bias,
                    np.asarray(float(cfg.seed)))
    return static, data


def _key(data: LoopData, stream: int, k):
    key = jax.random.key(data.seed.astype(jnp.uint32))
    return jax.random.fold_in(jax.random.fold_in(key, stream), jnp.asarray(k).astype(jnp.uint32))


# -- the command queue ---------------------------------------------------------------------------


def initial_queue(static: LoopStatic, u0, xp=jnp) -> Queue:
    """Every entry the initial input ``u0: (6,)``, acting since before the start."""
    q = static.queue
    u = xp.broadcast_to(xp.asarray(u0, dtype=float), (q, dt.NU))
    return Queue(xp.full(q, _BEFORE_START), xp.arange(-q, 0, dtype=float), u, u)


def delay_steps(static: LoopStatic, data: LoopData, k):
    """Plant steps between the measurement of control step ``k`` and its command's action:
    the latency plus that step's jitter, rounded to the plant step."""
    if not static.jitter:
        return data.latency_steps
    a, b, low, high = data.jitter[0], data.jitter[1], data.jitter[2], data.jitter[3]
    key = _key(data, 1, k)
    if static.jitter == "uniform":
        j = a + (b - a) * jax.random.uniform(key, dtype=jnp.float64)
    else:
        j = jnp.clip(a + b * jax.random.normal(key, dtype=jnp.float64), low, high)
    return data.latency_steps + jnp.round(j / PLANT_STEP_S)


def push(static: LoopStatic, data: LoopData, queue: Queue, k, us, ue, xp=jnp) -> Queue:
    """The queue with the command ``(us, ue)`` of control step ``k`` (measured at the global
    plant step ``k * n_sub``) added and the oldest entry dropped. ``xp=numpy`` keeps a queue
    without jitter on the host (the MPC's record of its own commands)."""
    act = k * static.n_sub + delay_steps(static, data, k)
    return Queue(xp.concatenate([queue.act[1:], xp.asarray(act, dtype=float)[None]]),
                 xp.concatenate([queue.idx[1:], xp.asarray(k, dtype=float)[None]]),
                 xp.concatenate([queue.us[1:], xp.asarray(us, dtype=float)[None]]),
                 xp.concatenate([queue.ue[1:], xp.asarray(ue, dtype=float)[None]]))


def command_on_step(static: LoopStatic, queue: Queue, g):
    """The command over global plant step ``g``: its value at the step's start, middle and end,
    each ``(6,)`` (the acting command's ramp; linear over the step)."""
    acting = queue.act <= g
    pick = jnp.argmax(jnp.where(acting, queue.idx, -jnp.inf))
    act, us, ue = queue.act[pick], queue.us[pick], queue.ue[pick]
    n = float(static.n_sub)

    def at(offset):
        frac = jnp.clip((g + offset - act) / n, 0.0, 1.0)
        return us + frac * (ue - us)

    return at(0.0), at(0.5), at(1.0)


# -- sensing -------------------------------------------------------------------------------------


def measure(static: LoopStatic, data: LoopData, p, x, u_applied, k):
    """What the controller measures at control step ``k`` of the plant state ``x: (15,)`` and
    the applied input ``u_applied: (6,)``: ``(x_plant (15,), x_st (9,), u (6,))``, noisy and
    biased per channel and consistent with each other (the plant state's velocity, heading and
    pose are rebuilt from the noisy speed, sideslip, heading error and path position; the axle
    wheel speeds of ``x_st`` average the noisy wheel speeds)."""
    x_st = dt.to_single_track(p, x)
    if not static.sensing:
        return x, x_st, u_applied
    z = jax.random.normal(_key(data, 0, k), (_N_DRAWS,), dtype=jnp.float64)
    err = data.noise * z[:N_CHANNELS] + data.bias
    w = x[dt.IW] + data.noise[_CH["omega_radps"]] * jnp.concatenate(
        [z[_CH["omega_radps"]][None], z[N_CHANNELS:]]) + data.bias[_CH["omega_radps"]]
    r = x_st[st.IR] + err[_CH["r_radps"]]
    beta = x_st[st.IBETA] + err[_CH["beta_deg"]]
    V = x_st[st.IV] + err[_CH["V_mps"]]
    s = x_st[st.IS] + err[_CH["s_m"]]
    dphi = x_st[st.IDPHI] + err[_CH["dphi_deg"]]
    e = x_st[st.IE] + err[_CH["e_m"]]
    theta = dphi - beta
    heading = x[dt.IPSI] - x[dt.ITHETA]  # the road's heading at the car
    ds, de = s - x[dt.IS], e - x[dt.IE]
    xm = x.at[dt.IX].add(ds * jnp.cos(heading) - de * jnp.sin(heading))
    xm = xm.at[dt.IY].add(ds * jnp.sin(heading) + de * jnp.cos(heading))
    xm = xm.at[dt.IPSI].add(theta - x[dt.ITHETA])
    xm = xm.at[dt.IVX].set(V * jnp.cos(beta)).at[dt.IVY].set(V * jnp.sin(beta)).at[dt.IR].set(r)
    xm = xm.at[dt.IW].set(w).at[dt.IS].set(s).at[dt.IE].set(e).at[dt.ITHETA].set(theta)
    # in single_track's order, its axle wheel speeds the means of w's fl, fr and rl, rr
    x_st_m = jnp.stack([r, beta, V, x_st[st.IDFZ], 0.5 * (w[0] + w[1]), 0.5 * (w[2] + w[3]), s,
                        dphi, e])
    u_m = u_applied.at[0].add(err[_CH["delta_deg"]])
    return xm, x_st_m, u_m
