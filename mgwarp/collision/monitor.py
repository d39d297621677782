"""The clearance of runs: per control step on the device (:class:`ClearanceMonitor`), of a recorded run at once
(:func:`run_clearance`), the summary-JSON record of either (:func:`clearance_summary`) and its plot."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels.clearance import accumulate_clearance, advance_step
from ..skin import Skin
from .clearance import Clearance, ClearanceArrays, _is_torch
from .pairs import ContactPairs, Table


# per control step, accumulated on the device ----------------------------------------------------------------------
class ClearanceMonitor:
    """The clearance of ``n_worlds`` worlds at every control step, accumulated on the device.

    Per step, :meth:`step` launches :meth:`Clearance.launch` on the worlds' MP centres and folds the result into
    running totals (and, with ``history_steps``, into per-step rows): no host synchronisation, no allocation, so
    a runner can call it inside a captured CUDA graph (the step index lives on the device). :meth:`read` copies
    everything to the host once, at the end.

    Args:
        clearance: The clearance evaluator (skin, pair list, table, radius, thresholds, device).
        n_worlds: Worlds per step.
        history_steps: Steps whose per-step values are kept (0: totals only). Steps past it still count in the
            totals.
        press_depth: A step whose deepest table reach exceeds this is a table press [m] (``run_task``'s 1 mm).

    Totals (device arrays, ``(n_worlds, ...)``): ``self_contact_steps``, ``self_overlap_max`` [m],
    ``pair_min_distance`` ``(n_worlds, n_pairs)`` [m] (``inf``: never closer than ``max_distance``),
    ``pair_contact_steps`` ``(n_worlds, n_pairs)``, ``table_depth_max`` [m], ``table_press_steps``; history
    (``(history_steps, n_worlds, ...)``): ``history_pair_distance``, ``history_self_contacts``,
    ``history_self_overlap``, ``history_closest_pair``, ``history_table_depth``. ``current`` holds the last
    step's :class:`ClearanceArrays`.
    """

    TOTALS = (
        "self_contact_steps",
        "self_overlap_max",
        "pair_min_distance",
        "pair_contact_steps",
        "table_depth_max",
        "table_press_steps",
    )
    HISTORY = (
        "history_pair_distance",
        "history_self_contacts",
        "history_self_overlap",
        "history_closest_pair",
        "history_table_depth",
    )

    def __init__(self, clearance: Clearance, n_worlds: int, history_steps: int = 0, press_depth: float = 1e-3):
        if n_worlds < 1 or history_steps < 0:
            raise ValueError(f"need n_worlds >= 1 and history_steps >= 0, got {n_worlds}, {history_steps}")
        if not (np.isfinite(press_depth) and press_depth >= 0):
            raise ValueError(f"press_depth must be a length >= 0 [m], got {press_depth}")
        self.clearance, self.n_worlds = clearance, int(n_worlds)
        self.history_steps, self.press_depth = int(history_steps), float(press_depth)
        dev, n_pairs, h = clearance.device, clearance.pairs.n_pairs, max(int(history_steps), 1)
        self.current = clearance.allocate(self.n_worlds)
        self.steps = wp.zeros(1, dtype=int, device=dev)
        self.pair_min_distance = wp.zeros((n_worlds, n_pairs), dtype=float, device=dev)
        self.pair_contact_steps = wp.zeros((n_worlds, n_pairs), dtype=int, device=dev)
        self.self_contact_steps = wp.zeros(n_worlds, dtype=int, device=dev)
        self.self_overlap_max = wp.zeros(n_worlds, dtype=float, device=dev)
        self.table_depth_max = wp.zeros(n_worlds, dtype=float, device=dev)
        self.table_press_steps = wp.zeros(n_worlds, dtype=int, device=dev)
        self.history_pair_distance = wp.zeros((h, n_worlds, n_pairs), dtype=float, device=dev)
        self.history_self_contacts = wp.zeros((h, n_worlds), dtype=int, device=dev)
        self.history_self_overlap = wp.zeros((h, n_worlds), dtype=float, device=dev)
        self.history_closest_pair = wp.zeros((h, n_worlds), dtype=int, device=dev)
        self.history_table_depth = wp.zeros((h, n_worlds), dtype=float, device=dev)
        self.reset()

    def reset(self) -> None:
        """Forget every step (totals, history and the step count)."""
        self.steps.zero_()
        self.pair_min_distance.fill_(np.inf)
        for a in (self.pair_contact_steps, self.self_contact_steps, self.self_overlap_max):
            a.zero_()
        for a in (self.table_depth_max, self.table_press_steps):
            a.zero_()
        for name in self.HISTORY:
            getattr(self, name).zero_()

    def step(self, points) -> ClearanceArrays:
        """Measure one step: ``points`` ``(n_worlds, N)`` vec3 Warp array, or a ``(n_worlds, N, 3)`` float32
        torch tensor on the clearance's device (viewed zero-copy) [m]. Returns this step's arrays (``current``,
        overwritten by the next step)."""
        q = points
        if _is_torch(points):
            q = wp.from_torch(points, dtype=wp.vec3)  # a (E, N, 3) tensor viewed as (E, N) vec3, zero-copy
        if q.shape[0] != self.n_worlds:
            raise ValueError(f"the monitor has {self.n_worlds} worlds, got points of {q.shape[0]}")
        c, out = self.clearance, self.current
        c.launch(q, out)
        wp.launch(
            accumulate_clearance,
            dim=(self.n_worlds, max(c.pairs.n_pairs, 1)),
            inputs=[
                self.steps,
                out.pair_distance,
                out.pair_contacts,
                out.self_contacts,
                out.self_overlap,
                out.closest_pair,
                out.table_depth,
                self.press_depth,
                int(self.history_steps > 0),
            ],
            outputs=[
                self.pair_min_distance,
                self.pair_contact_steps,
                self.self_contact_steps,
                self.self_overlap_max,
                self.table_depth_max,
                self.table_press_steps,
                *(getattr(self, name) for name in self.HISTORY),
            ],
            device=c.device,
        )
        wp.launch(advance_step, dim=1, outputs=[self.steps], device=c.device)
        return out

    def read(self) -> dict[str, np.ndarray]:
        """Everything on the host (one synchronisation): ``steps`` (int), the totals and, with a history, its rows
        for the steps measured (at most ``history_steps``)."""
        steps = int(self.steps.numpy()[0])
        out: dict = {"steps": steps}
        out.update({name: getattr(self, name).numpy() for name in self.TOTALS})
        if self.history_steps:
            n = min(steps, self.history_steps)
            out.update({name[len("history_") :]: getattr(self, name).numpy()[:n] for name in self.HISTORY})
        return out

    def summary(self, world: int = 0, top: int = 5) -> dict:
        """One world's numbers as a summary JSON records them (see :func:`clearance_summary`)."""
        r = self.read()
        return clearance_summary(
            self.clearance.pairs,
            steps=r["steps"],
            self_contact_steps=int(r["self_contact_steps"][world]),
            self_overlap_max=float(r["self_overlap_max"][world]),
            pair_min_distance=r["pair_min_distance"][world],
            pair_contact_steps=r["pair_contact_steps"][world],
            table_depth_max=float(r["table_depth_max"][world]),
            table_press_steps=int(r["table_press_steps"][world]),
            contact_distance=self.clearance.contact_distance,
            top=top,
        )


def clearance_summary(
    pairs: ContactPairs,
    steps: int,
    self_contact_steps: int,
    self_overlap_max: float,
    pair_min_distance: np.ndarray,
    pair_contact_steps: np.ndarray,
    table_depth_max: float,
    table_press_steps: int,
    contact_distance: float,
    top: int = 5,
) -> dict:
    """The clearance of one run as a summary JSON records it (lengths in mm): ``self_contact_steps``,
    ``self_overlap_max_mm``, ``table_depth_max_mm``, ``table_press_steps``, ``self_contact_distance_mm``, and
    ``closest_pairs``: the ``top`` link pairs that came closest, each with its smallest MP-centre distance and its
    steps in contact (pairs never closer than the culling distance are left out)."""
    order = np.argsort(pair_min_distance, kind="stable")
    closest = [
        {
            "pair": pairs.label(int(i)),
            "min_distance_mm": float(1e3 * pair_min_distance[i]),
            "contact_steps": int(pair_contact_steps[i]),
        }
        for i in order[:top]
        if np.isfinite(pair_min_distance[i])
    ]
    return {
        "clearance_steps": int(steps),
        "self_contact_steps": int(self_contact_steps),
        "self_overlap_max_mm": float(1e3 * self_overlap_max),
        "self_contact_distance_mm": float(1e3 * contact_distance),
        "closest_pairs": closest,
        "table_depth_max_mm": float(1e3 * table_depth_max),
        "table_press_steps": int(table_press_steps),
    }


@dataclass
class RunClearance:
    """The clearance of every step of a recorded run (:func:`run_clearance`); the fields of
    :class:`ClearanceResult`, each with a leading ``(T,)`` step axis, as numpy arrays."""

    pair_distance: np.ndarray
    pair_contacts: np.ndarray
    self_contacts: np.ndarray
    self_overlap: np.ndarray
    closest_pair: np.ndarray
    closest_distance: np.ndarray
    table_depth: np.ndarray
    table_points: np.ndarray
    contact_distance: float

    @property
    def in_self_contact(self) -> np.ndarray:
        return self.self_contacts > 0

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-step arrays by name (for ``np.savez``)."""
        return {name: getattr(self, name) for name in ClearanceArrays.RESULTS}

    def summary(self, pairs: ContactPairs, press_depth: float = 1e-3, top: int = 5) -> dict:
        """As :func:`clearance_summary` (the same numbers a :class:`ClearanceMonitor` gives)."""
        finite = np.isfinite(self.pair_distance)
        return clearance_summary(
            pairs,
            steps=len(self.self_contacts),
            self_contact_steps=int(np.count_nonzero(self.self_contacts != 0)),
            self_overlap_max=float(self.self_overlap.max(initial=0.0)),
            pair_min_distance=np.where(finite, self.pair_distance, np.inf).min(axis=0, initial=np.inf),
            pair_contact_steps=(self.pair_contacts > 0).sum(axis=0),
            table_depth_max=float(self.table_depth.max(initial=0.0)),
            table_press_steps=int(np.count_nonzero(~(self.table_depth <= press_depth))),
            contact_distance=self.contact_distance,
            top=top,
        )


def run_clearance(
    points,
    skin: Skin,
    pairs: ContactPairs,
    table: Table | None = Table(),
    chunk: int = 4096,
    device: wp.context.Devicelike = "cpu",
    **clearance_kwargs,
) -> RunClearance:
    """The clearance of every step of a recorded run: ``points`` ``(T, N, 3)`` MP centres [m] (numpy or torch),
    measured ``chunk`` steps at a time as worlds of one :class:`Clearance` (``clearance_kwargs``: its
    ``radius``, ``contact_distance``, ``max_distance``). Raises ``ValueError`` on non-finite MPs."""
    clearance = Clearance(skin, pairs, table=table, device=device, **clearance_kwargs)
    p = points.detach().cpu().numpy() if _is_torch(points) else np.asarray(points, dtype=np.float32)
    if p.ndim != 3:
        raise ValueError(f"points must be (T, N, 3), got shape {p.shape}")
    parts = [clearance.evaluate(p[i : i + chunk]) for i in range(0, len(p), max(int(chunk), 1))]
    values = {
        name: np.concatenate([getattr(r, name) for r in parts])
        if parts
        else np.zeros((0, pairs.n_pairs) if name.startswith("pair_") else 0)
        for name in ClearanceArrays.RESULTS
    }
    return RunClearance(**values, contact_distance=clearance.contact_distance)


def plot_clearance(
    run: RunClearance, pairs: ContactPairs, out, dt: float = 0.01, near: float = 0.05, title: str = ""
) -> None:
    """Clearance over time as a PNG at ``out``: the smallest MP-centre distance of every link pair that came
    closer than ``near`` [m] (the contact distance dashed), and the deepest table reach below it; ``dt``: seconds
    per step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = dt * np.arange(len(run.self_contacts))
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    d = np.where(np.isfinite(run.pair_distance), run.pair_distance, np.nan)
    close = np.flatnonzero(np.nanmin(np.where(np.isnan(d), np.inf, d), axis=0, initial=np.inf) < near)
    for k in close:
        a.plot(t, 1e3 * d[:, k], label=pairs.label(int(k)), linewidth=1)
    a.axhline(1e3 * run.contact_distance, color="k", linestyle="--", linewidth=0.8, label="contact")
    a.set_ylabel("closest MP centres [mm]")
    a.set_ylim(0, 1e3 * max(near, run.contact_distance) * 1.5)
    a.legend(fontsize=7, ncol=2)
    a.set_title(title or f"self-contact: {int(np.count_nonzero(run.self_contacts))} of {len(t)} steps")
    b.plot(t, 1e3 * run.table_depth, color="tab:brown")
    b.set_ylabel("table dip [mm]")
    b.set_xlabel("time [s]")
    fig.tight_layout()
    from pathlib import Path

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
