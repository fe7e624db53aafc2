"""Pictures of a rollout (matplotlib, no display needed)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..core.space import Space  # noqa: E402

SNAPSHOT_EPOCHS = (0, 5, 10, 50)


def snapshot_epochs(horizon: int, wanted=SNAPSHOT_EPOCHS) -> list[int]:
    ts = [t for t in wanted if t <= horizon]
    return ts if len(ts) == len(wanted) else sorted({int(round(f * horizon)) for f in (0, 0.1, 0.25, 1.0)})


def snapshots(rollout: dict[str, np.ndarray], space: Space, title: str = "", epochs=None):
    """Swarm positions at a few epochs (the paper's formation figure), with the
    target samples or the active tasks of that epoch where the task has them."""
    pos = rollout["positions"]
    T = pos.shape[0] - 1
    ts = list(epochs) if epochs is not None else snapshot_epochs(T)
    fig, axes = plt.subplots(1, len(ts), figsize=(3.2 * len(ts), 3.4), squeeze=False)
    for ax, t in zip(axes[0], ts):
        k = min(t, T - 1)
        if "target_samples" in rollout:
            y = rollout["target_samples"][k]
            ax.scatter(y[:, 0], y[:, 1], s=4, c="tab:red", alpha=0.25, label="target samples")
        if "tasks" in rollout:
            tk = rollout["tasks"][k]
            act = tk[:, 3] > 0
            ax.scatter(tk[act, 0], tk[act, 1], s=40 + 30 * tk[act, 2], marker="X", c="tab:orange",
                       edgecolors="k", label="tasks")
        ax.scatter(pos[t][:, 0], pos[t][:, 1], s=6, c="tab:blue", label="agents")
        ax.set_xlim(space.low[0], space.high[0])
        ax.set_ylim(space.low[1], space.high[1])
        ax.set_aspect("equal")
        ax.set_title(f"t = {t}")
        ax.tick_params(labelsize=7)
    axes[0][0].legend(loc="lower left", fontsize=6)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


#: the plan figure names the drones in a legend up to this many
LEGEND_DRONES = 20


def plan_figure(plan, title: str | None = None):
    """A flight plan at a glance: the top view of every drone's planned path
    (and, where the closed-loop check ran, the path the quadrotor model flew),
    and over time the closest pair on the separation ellipsoid (planned and
    flown), the peak speed, the peak acceleration and each drone's tracking
    error, against their limits. ``plan`` needs ``names``, ``polys``, ``arena``,
    ``duration`` and ``closed`` (a :class:`~drake_mfc.flight.planning.closedloop.ClosedLoop` or None)."""
    import matplotlib.pyplot as plt
    import numpy as np

    from ..flight.planning.plan import check_grid, separation_series

    a = plan.arena
    cl = getattr(plan, "closed", None)
    rows = 4 if cl is not None else 3
    fig = plt.figure(figsize=(13, 2.3 * rows + 0.8))
    gs = fig.add_gridspec(rows, 2, width_ratios=(1.1, 1.4))
    top = fig.add_subplot(gs[:, 0])
    lo, hi = a.bounds.low, a.bounds.high
    top.add_patch(plt.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ls="--", color="0.5",
                                label="arena bounds"))
    tg = check_grid(plan.duration, a.check_rate)
    cmap = plt.get_cmap("tab10")
    t0 = cl.timeline["start"] if cl is not None else 0.0
    for i, (name, poly) in enumerate(zip(plan.names, plan.polys)):
        p = poly.evaluate(tg)
        c = cmap(i % 10)
        top.plot(p[:, 0], p[:, 1], lw=0.9, color=c, label=name, ls="--" if cl is not None else "-")
        if cl is not None:
            m = (cl.t >= t0) & (cl.t <= t0 + plan.duration)
            top.plot(cl.position[m, i, 0], cl.position[m, i, 1], lw=1.5, color=c, alpha=0.8)
        top.plot(p[0, 0], p[0, 1], "o", color=c, ms=5)
        top.plot(p[-1, 0], p[-1, 1], "s", color=c, ms=4)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title(f"top view ({len(plan.names)} drones, {plan.duration:.0f} s; o start, s end)"
                  + ("\ndashed: planned, solid: flown by the quadrotor model" if cl is not None else ""), fontsize=10)
    if len(plan.names) <= LEGEND_DRONES:                  # a hundred names would hide the paths
        top.legend(fontsize=7, ncol=2, loc="upper left")
    ts, sep = separation_series(plan.polys, a.check_rate, a)
    speed = np.max([np.linalg.norm(p.evaluate(tg, 1)[:, :3], axis=1) for p in plan.polys], axis=0)
    acc = np.max([np.linalg.norm(p.evaluate(tg, 2)[:, :3], axis=1) for p in plan.polys], axis=0)
    panels = [(ts, sep, a.separation.horizontal, "closest pair (ellipsoid, m)", "m"),
              (tg, speed, a.v_max, "peak speed", "m/s"), (tg, acc, a.a_max, "peak acceleration", "m/s²")]
    axes = []
    for row, (x, y, lim, label, unit) in enumerate(panels):
        ax = fig.add_subplot(gs[row, 1])
        ax.plot(x, y, lw=1, color="C0", label=label + (" planned" if row == 0 and cl is not None else ""))
        if row == 0 and cl is not None and len(plan.names) > 1:
            from ..flight.planning.pairs import closest_series

            m = (cl.t >= t0) & (cl.t <= t0 + plan.duration)
            d = closest_series(a, cl.position[m])[0]
            ax.plot(cl.t[m] - t0, d, lw=1, color="C1", label="flown by the model")
        ax.axhline(lim, color="C3", ls="--", lw=1, label=("minimum " if row == 0 else "limit ") + f"{lim:g} {unit}")
        ax.set_ylabel(unit)
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
        axes.append(ax)
    if cl is not None:
        ax = fig.add_subplot(gs[3, 1])
        e = cl.error
        for i, n in enumerate(plan.names):
            ax.plot(cl.t - t0, e[:, i], lw=0.8, color=cmap(i % 10))
        ax.axhline(a.closed_loop.max_tracking_error, color="C3", ls="--", lw=1,
                   label=f"limit {a.closed_loop.max_tracking_error:g} m")
        ax.axvspan(-t0, 0, color="0.9", label="take-off, hover")
        ax.axvspan(plan.duration, cl.t[-1] - t0, color="0.95", label="hover, landing")
        ax.set_ylabel("tracking error (m)")
        ax.legend(fontsize=8, loc="upper right")
        ax.grid(alpha=0.3)
        axes.append(ax)
    axes[-1].set_xlabel("time from trajectory start (s)")
    fig.suptitle(title or f"flight plan: {plan.scenario.name or plan.scenario.task}, seed {plan.seed}, "
                          f"{plan.polys[0].n_pieces} {plan.trajectory_format} pieces per drone")
    fig.tight_layout()
    return fig


def flown_figure(plan, flight, errors):
    """Planned against flown: the top view of every drone's planned path (thin)
    and flown estimate (thick), and each drone's tracking error over time (for a
    rehearsal with the motors off: each estimate's distance from where the drone
    stood when the plan started, the positioning seen on the floor)."""
    import matplotlib.pyplot as plt
    import numpy as np

    if flight.rehearsal is not None:
        errors = {}
        for n, s in flight.samples.items():
            if len(s):
                stand = plan.polys[n].evaluate(np.array([0.0]))[0, :2]
                errors[n] = np.column_stack([s[:, 0], np.hypot(s[:, 1] - stand[0], s[:, 2] - stand[1])])

    fig, (top, err) = plt.subplots(1, 2, figsize=(12, 5.5), gridspec_kw={"width_ratios": (1, 1.3)})
    cmap = plt.get_cmap("tab10")
    for i, n in enumerate(plan.names):
        if n not in flight.samples:
            continue
        c = cmap(i % 10)
        poly = plan.polys[n]
        p = poly.evaluate(np.linspace(0, poly.duration, 400))
        top.plot(p[:, 0], p[:, 1], lw=0.8, ls="--", color=c)
        s = flight.samples[n]
        top.plot(s[:, 1], s[:, 2], lw=1.6, color=c, label=n)
        if n in errors and len(errors[n]):
            err.plot(errors[n][:, 0], errors[n][:, 1], lw=1, color=c, label=n)
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("top view: planned (dashed) and flown estimate (solid)")
    if len(plan.names) <= LEGEND_DRONES:                  # a hundred names would hide the paths
        top.legend(fontsize=7, ncol=2, loc="upper left")
    err.set_xlabel("time from trajectory start (s)")
    if flight.rehearsal is None:
        err.set_ylabel("distance from the plan (m)")
        err.set_title("tracking error")
    else:
        err.set_ylabel("horizontal distance from its spot (m)")
        err.set_title("rehearsal, motors off: each estimate on the floor (tracking not checked)")
    err.grid(alpha=0.3)
    status = "landed, no fault" if flight.ok else "aborted: " + "; ".join(f"{k} {v}" for k, v in flight.faults.items())
    what = "rehearsed (motors off)" if flight.rehearsal is not None else "flown"
    fig.suptitle(f"{what}: {len(flight.samples)} drones, start {flight.start_method or 'not reached'}\n{status}"[:300],
                 fontsize=9)
    fig.tight_layout()
    return fig
