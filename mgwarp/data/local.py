"""Local-inverse training pairs: i.i.d. small joint moves around given (or uniformly drawn) configurations.

A traversal pair joins two states of one IK traversal 10-150 steps apart, so a model trained on them learns long
moves along the traversals it has seen. In the closed loop the controller is asked, every 10 ms, for the joint
move that takes the body from its current morphology to one a few millimetres away, from states the traversals
never visited. A local pair asks exactly that, everywhere: ``q0`` is a state of a pool (e.g. the states of
traversals, or of a task region) plus an optional Gaussian jitter, or a configuration drawn uniformly within the
joint limits; ``dq`` is a random move in all joints at a random scale (log-uniform between ``scale_min`` and
``scale_max`` [rad or m] per pair, each joint moving with probability ``p_move``); ``q0`` and ``q0 + dq`` are kept
inside the joint limits (``dq`` is the clipped move). M0 = FK(q0) and dM = FK(q0 + dq) - M0 come from the Warp
FK kernel (one launch for both), so the batch is exact by construction.

Collision-free pairs (``clearance``, a :class:`mgwarp.collision.Clearance`): the pool is reduced to its
collision-free states once (no MP pair of the checked link pairs in contact, no MP sphere in the table, as
``clearance`` measures them), and a pair whose start (when it is not a pool state as it is: uniform draws, jittered
states) or target ``q0 + dq`` is not collision-free is dropped and drawn again, so that every ``q0`` and
``q0 + dq`` of every batch is collision-free. ``states_dropped`` counts the pool states left out, ``drawn`` and
``rejected`` the pairs drawn and dropped. A target whose MPs all move less than half its start's distance from
self-contact (and less than its distance from the table) cannot collide and is not checked.

Batches are :class:`~mgwarp.data.stream.PairBatch` objects like the traversal sources'. The stream is endless
(``steps_per_epoch`` of the training sets its epochs), or finite with ``batches`` (the same batches every
pass: a validation set). Its randomness comes from a torch generator seeded by ``(seed, epoch)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from ..devices import warp_device
from ..kinematics import Kinematics
from ..robot import Robot
from ..skin import Skin
from .stream import PairBatch

if TYPE_CHECKING:
    from ..collision import Clearance


class LocalPairs:
    """Batches of local pairs ``(q0, dq, M0, dM)`` (see the module docstring).

    Args:
        robot: The robot.
        skin: Its skin.
        batch_size: Pairs per batch.
        states: ``(n_states, n_dof)`` pool of start configurations (numpy or torch) [rad or m]; None: every
            ``q0`` drawn uniformly within ``robot.sampling_limits`` shrunk by ``margin``.
        device: Warp/torch device of the batches.
        seed: Seed of the stream.
        scale_min: Smallest per-pair move scale [rad or m] (> 0).
        scale_max: Largest per-pair move scale [rad or m] (>= ``scale_min``); each joint's move is the scale times
            a standard normal draw.
        p_move: Probability that a joint moves in a pair (each joint independently; a pair where none would is
            given one).
        state_noise: Standard deviation of a Gaussian jitter added to pool states [rad or m] (0: the states).
        margin: Distance kept from the joint limits for ``q0`` [rad or m] (``q0 + dq`` may reach the limits), at
            most a quarter of a joint's range.
        batches: Number of batches of a finite stream (the same ones on every pass), None: endless.
        clearance: Keep only collision-free starts and targets, as this measures them (see the module
            docstring); None: no check.

    Raises:
        ValueError: Bad sizes, scales, probabilities or states outside the joint limits; a ``clearance`` pool
            with no collision-free state.
    """

    #: Batches drawn at most to fill one batch of collision-free pairs before giving up (``clearance``).
    MAX_DRAWS = 100

    def __init__(
        self,
        robot: Robot,
        skin: Skin,
        batch_size: int,
        states: np.ndarray | torch.Tensor | None = None,
        device: wp.context.Devicelike = "cpu",
        seed: int = 0,
        scale_min: float = 1e-3,
        scale_max: float = 0.05,
        p_move: float = 1.0,
        state_noise: float = 0.0,
        margin: float = 0.0,
        batches: int | None = None,
        clearance: Clearance | None = None,
    ):
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not (np.isfinite(scale_min) and np.isfinite(scale_max) and 0 < scale_min <= scale_max):
            raise ValueError(f"need 0 < scale_min <= scale_max (finite), got {scale_min}, {scale_max}")
        if not 0 < p_move <= 1:
            raise ValueError(f"p_move must lie in (0, 1], got {p_move}")
        if not (np.isfinite(state_noise) and state_noise >= 0 and np.isfinite(margin) and margin >= 0):
            raise ValueError(f"state_noise and margin must be finite and >= 0, got {state_noise}, {margin}")
        if batches is not None and int(batches) < 1:
            raise ValueError(f"batches must be None (endless) or >= 1, got {batches}")
        skin.check_robot(robot)
        self.robot, self.skin, self.batch_size = robot, skin, int(batch_size)
        self.device = warp_device(device)
        self.torch_device = torch.device(wp.device_to_torch(self.device))
        self.seed, self.epoch = int(seed), 0
        self.scale_min, self.scale_max, self.p_move = float(scale_min), float(scale_max), float(p_move)
        self.state_noise, self.margin = float(state_noise), float(margin)
        self.batches = None if batches is None else int(batches)
        self.kin = Kinematics(robot, skin, device=self.device)
        limits = torch.as_tensor(robot.sampling_limits, dtype=torch.float32, device=self.torch_device)
        self.lower, self.upper = limits[:, 0], limits[:, 1]
        # per joint at most a quarter of its range (a gripper finger's 4 cm leave room for no 5 cm margin)
        self._margins = torch.clamp((self.upper - self.lower) / 4, max=self.margin)
        self.states = None
        if states is not None:
            s = torch.as_tensor(states, dtype=torch.float32, device=self.torch_device)
            if s.ndim != 2 or s.shape[1] != robot.dof_count or len(s) == 0:
                raise ValueError(f"states must be (n_states >= 1, {robot.dof_count}), got {tuple(s.shape)}")
            if not torch.isfinite(s).all():
                raise ValueError("states contain NaN or inf")
            tol = 1e-4
            if torch.any(s < self.lower - tol) or torch.any(s > self.upper + tol):
                raise ValueError("states lie outside the robot's joint limits")
            self.states = s.contiguous()
        self.clearance = clearance
        self.drawn = self.rejected = self.states_dropped = 0
        if clearance is not None and clearance.skin.points_fingerprint() != skin.points_fingerprint():
            raise ValueError("clearance was made for another skin than this one")
        self.screened = 0
        self._slack = None
        if clearance is not None and self.states is not None:
            # the starts a pool state gives (as draw() clamps them), checked once, with their slacks (see _sure)
            s = torch.minimum(torch.maximum(self.states, self.lower + self._margins), self.upper - self._margins)
            keep, slack = [], []
            for x in s.split(8192):
                points = self.kin.points(x.contiguous())
                r = clearance.evaluate(points)
                keep.append((r.self_contacts == 0) & (r.table_depth <= 0))
                slack.append(self._slacks(points, r))
            keep = torch.cat(keep)
            if not keep.any():
                raise ValueError(f"none of the {len(keep)} states is collision-free (clearance)")
            self.states_dropped, self.states = int((~keep).sum()), s[keep].contiguous()
            self._slack = torch.cat(slack)[keep].contiguous()

    def __len__(self) -> int:
        if self.batches is None:
            raise TypeError("an endless LocalPairs stream has no len(); pass batches= for a finite one")
        return self.batches

    def set_epoch(self, epoch: int) -> None:
        """Restart an endless stream at the point fixed by ``(seed, epoch)`` (a finite one is the same always)."""
        self.epoch = int(epoch)

    def _generator(self) -> torch.Generator:
        key = (self.seed, 0 if self.batches is not None else self.epoch, 0x10CA1)
        g = torch.Generator(device=self.torch_device)
        g.manual_seed(int(np.random.SeedSequence(key).generate_state(1, np.uint64)[0] >> np.uint64(1)))
        return g

    def draw(self, generator: torch.Generator, count: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``count`` (default ``batch_size``) pairs' ``q0`` and ``dq`` ``(count, n_dof)``, drawn from ``generator``."""
        return self._draw(generator, count)[:2]

    def _draw(self, generator: torch.Generator, count: int | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`draw`, and the pool state of each pair (``(count,)`` indices; None without a pool)."""
        b, n, dev = self.batch_size if count is None else int(count), self.robot.dof_count, self.torch_device
        pick = None
        lo, hi = self.lower + self._margins, self.upper - self._margins
        if self.states is None:
            q0 = lo + (hi - lo) * torch.rand((b, n), generator=generator, device=dev)
        else:
            pick = torch.randint(len(self.states), (b,), generator=generator, device=dev)
            q0 = self.states[pick]
            if self.state_noise > 0:
                q0 = q0 + self.state_noise * torch.randn((b, n), generator=generator, device=dev)
            q0 = torch.minimum(torch.maximum(q0, lo), hi)
        log_lo, log_hi = np.log(self.scale_min), np.log(self.scale_max)
        scale = torch.exp(log_lo + (log_hi - log_lo) * torch.rand((b, 1), generator=generator, device=dev))
        step = scale * torch.randn((b, n), generator=generator, device=dev)
        if self.p_move < 1:
            moving = torch.rand((b, n), generator=generator, device=dev) < self.p_move
            none = ~moving.any(dim=1)
            forced = torch.randint(n, (b,), generator=generator, device=dev)
            moving[none, forced[none]] = True
            step = step * moving
        q1 = torch.minimum(torch.maximum(q0 + step, self.lower), self.upper)
        return q0.contiguous(), (q1 - q0).contiguous(), pick

    #: Safety margin of :meth:`_sure` against float32 rounding [m].
    SURE_MARGIN = 1e-5

    def _slacks(self, points: torch.Tensor, r) -> torch.Tensor:
        """``(B, 2)`` [m] how far a collision-free morphology is from collision: ``[:, 0]`` its closest checked MP
        pair's distance minus the contact distance (``max_distance`` when none is resolved), ``[:, 1]`` the least,
        over its MPs, of the larger of the MP's horizontal distance to the table's footprint and the height of its
        sphere's bottom over the top (``inf`` without a table)."""
        c = self.clearance
        closest = torch.as_tensor(r.closest_distance, device=points.device).clamp(max=c.max_distance)
        out = torch.empty((len(points), 2), dtype=torch.float32, device=points.device)
        out[:, 0] = closest - c.contact_distance
        if c.table is None:
            out[:, 1] = torch.inf
        else:
            t = c.table
            dx = ((points[..., 0] - t.center[0]).abs() - t.size[0] / 2).clamp(min=0)
            dy = ((points[..., 1] - t.center[1]).abs() - t.size[1] / 2).clamp(min=0)
            height = points[..., 2] - c.radius - t.top
            out[:, 1] = torch.maximum(torch.sqrt(dx**2 + dy**2), height).amin(-1)
        return out

    def _sure(self, slack: torch.Tensor, m0: torch.Tensor, m1: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: targets ``m1`` that are surely collision-free without a check: no MP moves further than
        ``d`` from its collision-free start ``m0`` with slacks ``slack`` (:meth:`_slacks`), and a checked MP pair
        comes at most ``2 d`` closer, an MP reaches into the table only by moving at least as far as both its
        horizontal distance to the footprint and its sphere's height over the top."""
        d = (m1 - m0).norm(dim=-1).amax(-1) + self.SURE_MARGIN
        return (2 * d < slack[:, 0]) & (d < slack[:, 1])

    def clear(self, points: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: the morphologies ``points`` ``(B, N, 3)`` [m] that are collision-free by ``clearance``
        (no MP pair of its link pairs in contact, no MP sphere in its table)."""
        r = self.clearance.evaluate(points)
        return (r.self_contacts == 0) & (r.table_depth <= 0)

    def _clear_batch(self, generator: torch.Generator) -> PairBatch:
        """A batch of collision-free pairs: draws of :meth:`draw` whose start and target are collision-free, in
        the order drawn. Each draw asks for the pairs still missing over the share of pairs kept so far (plus 10%
        and 4), so that one draw usually fills the batch. Targets that move no MP far enough from their clear start
        to collide (:meth:`_sure`) are not checked (``screened`` counts them): the kept pairs are those a check of
        every target keeps."""
        b = self.batch_size
        check_start = self.states is None or self.state_noise > 0  # a pool state as it is was checked once
        q0s, dqs, m0s, m1s, have = [], [], [], [], 0
        for _ in range(self.MAX_DRAWS):
            kept = 1.0 if self.drawn == 0 else max(0.05, 1 - self.rejected / self.drawn)
            n = int(math.ceil(1.1 * (b - have) / kept)) + 4
            q0, dq, pick = self._draw(generator, n)
            m = self.kin.points(torch.cat([q0, q0 + dq]).contiguous())
            if check_start:  # uniform draws or jittered pool states: the starts are checked first
                r = self.clearance.evaluate(m[:n])
                ok0, slack = (r.self_contacts == 0) & (r.table_depth <= 0), self._slacks(m[:n], r)
            else:  # checked pool states
                ok0, slack = torch.ones(n, dtype=torch.bool, device=m.device), self._slack[pick]
            ok = ok0 & self._sure(slack, m[:n], m[n:])
            self.screened += int(ok.sum())
            unsure = torch.nonzero(ok0 & ~ok).squeeze(1)  # the targets checked
            if len(unsure):
                ok[unsure] = self.clear(m[n:][unsure].contiguous())
            take = torch.nonzero(ok).squeeze(1)[: b - have]
            self.drawn, self.rejected = self.drawn + n, self.rejected + int((~ok).sum())
            q0s.append(q0[take]), dqs.append(dq[take]), m0s.append(m[:n][take]), m1s.append(m[n:][take])
            have += len(take)
            if have == b:
                m0 = torch.cat(m0s)
                return PairBatch(q0=torch.cat(q0s), dq=torch.cat(dqs), m0=m0, dm=torch.cat(m1s) - m0)
        raise ValueError(
            f"only {have} of {self.drawn} drawn pairs are collision-free (start and target): too few for a batch "
            f"of {b} in {self.MAX_DRAWS} draws; draw smaller moves (scale_max) or states further from contact"
        )

    def make_batch(self, q0: torch.Tensor, dq: torch.Tensor) -> PairBatch:
        """The batch of given starts ``q0`` and moves ``dq`` ``(B, n_dof)``: M0 = FK(q0), dM = FK(q0 + dq) - M0."""
        b = q0.shape[0]
        m = self.kin.points(torch.cat([q0, q0 + dq]).contiguous())
        m0 = m[:b]
        return PairBatch(q0=q0, dq=dq, m0=m0, dm=m[b:] - m0)

    def __iter__(self) -> Iterator[PairBatch]:
        g = self._generator()
        k = 0
        while self.batches is None or k < self.batches:
            yield self.make_batch(*self.draw(g)) if self.clearance is None else self._clear_batch(g)
            k += 1
