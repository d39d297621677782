"""The MorphoGuard dataset on disk: ``.npz`` shards of whole traversals plus a JSON manifest.

A dataset folder holds ``manifest.json``, ``skin.npz`` and ``shard_NNNNN.npz`` files. Each shard stores, for a
group of traversals: ``traversal_id (T,)``, ``split (T,)`` (0 train, 1 val, 2 test), ``q (T, steps, n_dof)``,
``tracking_error (T, steps)``, ``pairs (P, 3)`` as (traversal row, start step, goal step), and optionally
``morphology (T, steps, N, 3)``. Morphology is otherwise rebuilt from q by the FK kernel at batch time (in
simulation M = T(q)·P_e exactly). Shards and the manifest are written atomically and carry SHA-256 checksums;
a shard's content depends only on the seed and its index, so ``resume`` continues with no lost or duplicated
pairs and gives the same files as an uninterrupted run (and can regenerate a missing or corrupt shard). The skin
and manifest are written with the first shard, so a run that fails before it leaves nothing to resume.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from ..devices import warp_device
from ..fileio import remove_stale_temp_files, sha256_file, write_stream_atomic
from ..progress import Progress
from ..robot import Robot, default_robot_path
from ..skin import Skin
from .pairs import SPLITS, IntervalMixture, assign_splits, build_pairs_many, expected_pairs_per_traversal
from .traversal import TraversalConfig, run_traversals, tracked_points

DATASET_FORMAT = "mgwarp-dataset/1"
MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset folder that is missing, corrupt, or inconsistent with the requested settings."""


def _robot_spec(robot: Robot) -> str:
    return "default" if robot.source == default_robot_path() else str(robot.source)


def load_dataset_robot(spec: str, options: dict | None = None) -> Robot:
    """The robot a dataset was made with: ``spec`` (its ``robot``: a path or "default") loaded with ``options``
    (its ``robot_options``, ``Robot.load_options``: package dirs, allow_missing_meshes, start pose)."""
    return Robot.from_file(default_robot_path() if spec == "default" else spec, **(options or {}))


def generate_dataset(
    out: str | Path,
    n_pairs: int,
    robot: Robot | None = None,
    skin: Skin | None = None,
    seed: int = 0,
    traversal: TraversalConfig | None = None,
    mixture: IntervalMixture | None = None,
    traversals_per_shard: int = 256,
    device: wp.context.Devicelike = "cpu",
    resume: bool = False,
    store_morphology: bool = False,
    max_shards: int | None = None,
    progress: bool = True,
    workers: int = 1,
) -> dict:
    """Generate (or, with ``resume``, finish) a dataset of ``n_pairs`` pairs in ``out``; returns the manifest.

    Args:
        out: Dataset folder.
        n_pairs: Pairs to produce in total (the last shard is trimmed to hit it exactly).
        robot, skin: Default: the shipped robot and its default skin.
        seed: Seed of everything random (waypoints, intervals, splits).
        traversal: Traversal settings; mixture: interval distribution.
        traversals_per_shard: Traversals run as one IK batch and stored as one shard.
        device: Warp device for the traversals.
        resume: Continue a dataset in ``out`` made with the same settings; shards that are missing or corrupt are
            regenerated (with a notice on stderr), since each depends only on the seed and its index.
        store_morphology: Also store M per state (float32), as real-robot or noisy data would be.
        max_shards: Stop after writing this many new shards (for time-boxed runs); resume later.
        progress: Show the pairs done: a bar on a terminal, else a line with an ETA at least every ~10 s
            (:class:`~mgwarp.progress.Progress`).
        workers: Processes generating shards at once (``device`` "cpu" only, where a Warp launch runs on one
            core); the files are the same as with one.
    """
    for name, value in (("n_pairs", n_pairs), ("traversals_per_shard", traversals_per_shard)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value}")
    if max_shards is not None and (int(max_shards) != max_shards or max_shards < 1):
        raise ValueError(f"max_shards must be an integer >= 1 or None, got {max_shards}")
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers}")
    try:
        device = warp_device(device)
    except ValueError as exc:
        raise ValueError(f"unknown Warp device {device!r} ({exc}); use e.g. 'cpu' or 'cuda:0'") from None
    if workers > 1 and device != "cpu":
        raise ValueError(f"workers > 1 is for device 'cpu' (one {device} runs a shard's traversals in parallel)")
    robot = robot or Robot.default()
    robot.require_dof("data generation")
    skin = skin or Skin.sample(robot)
    skin.check_robot(robot)
    traversal = traversal or TraversalConfig()
    mixture = mixture or IntervalMixture()
    out = Path(out)
    robot_spec = _robot_spec(robot)
    per_traversal = expected_pairs_per_traversal(traversal.steps, mixture)
    if per_traversal < 1:
        raise ValueError(f"traversals of {traversal.steps} steps are too short for intervals up to {mixture.high}")
    planned = int(np.ceil(1.25 * n_pairs / per_traversal)) + 3
    config = {
        "n_pairs": int(n_pairs),
        "seed": int(seed),
        "robot": robot_spec,
        **({"robot_options": robot.load_options} if robot.load_options else {}),  # absent: from_file's defaults
        "robot_fingerprint": robot.fingerprint(),
        "n_points": skin.n_points,
        "n_dof": robot.dof_count,
        "joint_names": robot.joint_names,
        "traversal": traversal.to_dict(),
        "tracked_points": tracked_points(skin, traversal.tracked_regions).tolist(),
        "mixture": mixture.to_dict(),
        "traversals_per_shard": int(traversals_per_shard),
        "planned_traversals": planned,
        "store_morphology": bool(store_morphology),
    }
    # val/test come from the traversals certain to be generated, so small datasets get all three splits
    needed = min(planned, int(np.ceil(n_pairs / per_traversal)))
    splits = np.zeros(planned, dtype=np.int8)
    splits[:needed] = assign_splits(needed, seed)

    job = _ShardJob(
        out=out,
        robot_spec=robot_spec,
        robot_options=dict(robot.load_options),
        robot_fingerprint=config["robot_fingerprint"],
        skin=skin,
        traversal=traversal,
        mixture=mixture,
        seed=int(seed),
        splits=splits,
        traversals_per_shard=int(traversals_per_shard),
        device=device,
        store_morphology=bool(store_morphology),
    )

    def make_shard(index: int, done_pairs: int) -> dict:
        """Shard ``index`` with the pairs still missing after ``done_pairs`` (see :func:`_write_shard`)."""
        return _write_shard(job, index, _shard_pairs(job, index)[: n_pairs - done_pairs], robot)

    manifest_path = out / MANIFEST
    if manifest_path.exists():
        if not resume:
            raise DatasetError(f"{out} already holds a dataset; pass resume=True (--resume) or choose another folder")
        manifest = read_manifest(out)
        remove_stale_temp_files(out)  # half-written shards or manifest of a killed run
        diff = [k for k in config if manifest["config"].get(k) != config[k]]
        if diff:
            raise DatasetError(f"{out} was generated with different settings ({', '.join(diff)}); cannot resume")
        if not np.array_equal(Skin.load(out / "skin.npz", robot=robot).local_position, skin.local_position):
            raise DatasetError(f"{out}/skin.npz differs from the skin of this run; cannot resume")
        _repair_shards(out, manifest, make_shard)
        fresh = False
    else:
        manifest = {"format": DATASET_FORMAT, "config": config, "shards": [], "complete": False}
        fresh = True  # skin and manifest are written with the first shard: a run that fails before leaves none

    done_pairs = sum(s["n_pairs"] for s in manifest["shards"])
    # (index, its pairs after the trim) of every shard to write: a shard's pairs need no IK
    todo, expected = [], done_pairs
    while expected < n_pairs and (max_shards is None or len(todo) < max_shards):
        index = len(manifest["shards"]) + len(todo)
        todo.append((index, _shard_pairs(job, index)[: n_pairs - expected]))
        expected += len(todo[-1][1])
    if fresh and todo:
        out.mkdir(parents=True, exist_ok=True)
    with Progress(n_pairs, "data", unit="pair", initial=done_pairs, enabled=progress, unit_scale=True) as bar:
        for shard in _run_shard_jobs(job, todo, robot, workers):
            if fresh:
                skin.save(out / "skin.npz")
                fresh = False
            manifest["shards"].append(shard)
            done_pairs += shard["n_pairs"]
            manifest["complete"] = done_pairs >= n_pairs
            _write_manifest(out, manifest)
            bar.update(shard["n_pairs"])
    return manifest


@dataclass(frozen=True)
class _ShardJob:
    """What every shard of one dataset shares (picklable, for worker processes)."""

    out: Path
    robot_spec: str
    robot_options: dict
    robot_fingerprint: str
    skin: Skin
    traversal: TraversalConfig
    mixture: IntervalMixture
    seed: int
    splits: np.ndarray  # (planned_traversals,) split code per traversal
    traversals_per_shard: int
    device: str
    store_morphology: bool

    def traversal_ids(self, index: int) -> np.ndarray:
        first = index * self.traversals_per_shard
        if first >= len(self.splits):
            raise DatasetError("planned traversals exhausted before reaching n_pairs (interval mixture too long?)")
        return np.arange(first, min(first + self.traversals_per_shard, len(self.splits)))


def _shard_pairs(job: _ShardJob, index: int) -> np.ndarray:
    """``(P, 3)`` int32 (traversal row, start step, goal step) of shard ``index``, held-out pairs first, before
    the trim of the last shard; depends only on the seed, the traversal ids and the interval mixture."""
    ids = job.traversal_ids(index)
    rngs = [np.random.default_rng([job.seed, int(tid), 1]) for tid in ids]
    steps, owner = build_pairs_many(job.traversal.steps, job.mixture, rngs)
    pairs = np.concatenate([owner.astype(np.int32)[:, None], steps], axis=1)
    held_out = job.splits[ids][pairs[:, 0]] != 0
    return np.concatenate([pairs[held_out], pairs[~held_out]])


def _write_shard(job: _ShardJob, index: int, pairs: np.ndarray, robot: Robot) -> dict:
    """Run, write and describe shard ``index`` with ``pairs``, those of :func:`_shard_pairs` after the trim of
    the last shard; its content depends only on the seed, the index and that trim."""
    ids = job.traversal_ids(index)
    batch = run_traversals(robot, job.skin, ids, job.traversal, job.seed, job.device)
    q = np.ascontiguousarray(batch.q.numpy().transpose(1, 0, 2))
    err = np.ascontiguousarray(batch.tracking_error.numpy().T)
    split = job.splits[ids]
    arrays = {"traversal_id": ids, "split": split, "q": q, "tracking_error": err, "pairs": pairs}
    if job.store_morphology:
        from ..kinematics import Kinematics

        kin = Kinematics(robot, job.skin, device=job.device)
        arrays["morphology"] = kin.points(q.reshape(-1, robot.dof_count)).reshape(*q.shape[:2], job.skin.n_points, 3)
    name = f"shard_{index:05d}.npz"
    write_stream_atomic(job.out / name, lambda f: np.savez(f, **arrays))
    return {
        "file": name,
        "sha256": sha256_file(job.out / name),
        "n_traversals": len(ids),
        "n_pairs": len(pairs),
        "n_pairs_by_split": [int(np.sum(split[pairs[:, 0]] == s)) for s in range(len(SPLITS))],
        "first_traversal": int(ids[0]),
    }


_worker_robots: dict[str, Robot] = {}


def _shard_in_worker(job: _ShardJob, index: int, pairs: np.ndarray) -> dict:
    """:func:`_write_shard` in a worker process, with the robot loaded once per process from its spec."""
    if job.robot_spec not in _worker_robots:
        wp.config.quiet = True
        robot = load_dataset_robot(job.robot_spec, job.robot_options)
        if robot.fingerprint() != job.robot_fingerprint:
            raise DatasetError(f"robot {job.robot_spec} loads differently in a worker process; generate with workers=1")
        _worker_robots[job.robot_spec] = robot
    return _write_shard(job, index, pairs, _worker_robots[job.robot_spec])


def _run_shard_jobs(job: _ShardJob, todo: list[tuple[int, np.ndarray]], robot: Robot, workers: int) -> Iterator[dict]:
    """The shards of ``todo`` ((index, pairs) each), yielded in index order; with ``workers > 1`` made by
    that many spawned processes, the next ones running while earlier ones are yielded."""
    if workers == 1 or len(todo) <= 1:
        for index, pairs in todo:
            yield _write_shard(job, index, pairs, robot)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    # one traversal here first: the workers then load the compiled kernels from Warp's cache, none compiles them
    run_traversals(robot, job.skin, job.traversal_ids(todo[0][0])[:1], job.traversal, job.seed, job.device)
    context = multiprocessing.get_context("spawn")  # no forked Warp/CUDA state
    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=context) as pool:
        futures = [pool.submit(_shard_in_worker, job, index, pairs) for index, pairs in todo]
        try:
            for future in futures:
                try:
                    yield future.result()
                except BrokenProcessPool as exc:
                    raise DatasetError(
                        f"a data worker process died ({exc}); the shards so far are kept: resume with workers=1, "
                        "or from a script file (spawned workers re-import the main module)"
                    ) from exc
        finally:
            for future in futures:
                future.cancel()


def _repair_shards(out: Path, manifest: dict, make_shard) -> None:
    """Regenerate the shards of ``manifest`` that are missing or corrupt (resume), checking that each new one
    holds the same traversals and pairs as its manifest entry; prints a notice per shard."""
    done_pairs = 0
    for index, entry in enumerate(manifest["shards"]):
        problem = _shard_problem(out, entry)
        if problem is not None:
            print(f"mgwarp: shard {out / entry['file']} is {problem}; regenerating it", file=sys.stderr)
            shard = make_shard(index, done_pairs)
            keys = ("file", "n_traversals", "n_pairs", "n_pairs_by_split", "first_traversal")
            if any(shard[k] != entry[k] for k in keys):
                raise DatasetError(
                    f"regenerated shard {out / entry['file']} does not match its manifest entry; regenerate the "
                    "dataset in a new folder"
                )
            entry["sha256"] = shard["sha256"]  # same pairs; q may differ in the last bits on another device
            _write_manifest(out, manifest)
        done_pairs += entry["n_pairs"]


def _write_manifest(out: Path, manifest: dict) -> None:
    write_stream_atomic(out / MANIFEST, lambda f: f.write(json.dumps(manifest, indent=1).encode()))


def read_manifest(path: str | Path) -> dict:
    """The manifest of a dataset folder, checked for format."""
    path = Path(path)
    file = path / MANIFEST
    if not file.is_file():
        raise DatasetError(f"{path} is not a dataset folder (no {MANIFEST})")
    try:
        manifest = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{file} is not valid JSON: {exc}") from exc
    if manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{file}: unknown dataset format {manifest.get('format')!r}, expected {DATASET_FORMAT}")
    return manifest


def _shard_problem(root: Path, shard: dict) -> str | None:
    """Why shard ``shard`` of the dataset in ``root`` cannot be used ("missing", "corrupt ..."), or None."""
    path = root / shard["file"]
    if not path.is_file():
        return "missing"
    if sha256_file(path) != shard["sha256"]:
        return "corrupt (checksum mismatch)"
    return None


def _check_shard(root: Path, shard: dict) -> None:
    problem = _shard_problem(root, shard)
    if problem == "missing":
        raise DatasetError(f"shard {root / shard['file']} listed in the manifest is missing")
    if problem is not None:
        raise DatasetError(
            f"shard {root / shard['file']} is {problem}; regenerate it with `mgwarp data generate --resume` "
            "(same options) or generate_dataset(..., resume=True)"
        )


def incomplete_warning(manifest: dict, path: str | Path) -> str | None:
    """A warning for a dataset whose generation was interrupted (None when complete): shards and pairs so far,
    and how to finish it."""
    if manifest.get("complete", False):
        return None
    shards = manifest["shards"]
    done, total = sum(s["n_pairs"] for s in shards), manifest["config"]["n_pairs"]
    estimate = ""
    if shards and done:
        per_shard = done / len(shards)
        estimate = f" of about {len(shards) + int(np.ceil((total - done) / per_shard))}"
    return (
        f"warning: dataset {path} is incomplete: {len(shards)}{estimate} shards, {done} of {total} pairs; finish it "
        f"with `mgwarp data generate --out {path} --resume`"
    )


@dataclass
class SplitData:
    """All states and pairs of one split, in memory.

    Attributes:
        q: ``(n_states, n_dof)`` float32 states of the split's traversals, traversal after traversal.
        pairs: ``(n_pairs, 2)`` int64 indices into ``q`` of (start, goal) states.
        interval: ``(n_pairs,)`` step interval of each pair.
        morphology: ``(n_states, N, 3)`` stored morphology, when the dataset has it.
        traversal_id: ``(n_traversals,)`` ids of the split's traversals.
    """

    q: np.ndarray
    pairs: np.ndarray
    interval: np.ndarray
    morphology: np.ndarray | None
    traversal_id: np.ndarray


class Dataset:
    """Read access to a dataset folder: manifest, robot, skin, and split data (checksums verified)."""

    def __init__(self, path: str | Path, verify: bool = True):
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        self.config = self.manifest["config"]
        self.robot = load_dataset_robot(self.config["robot"], self.config.get("robot_options"))
        if self.robot.fingerprint() != self.config["robot_fingerprint"]:
            raise DatasetError(f"{self.path}: the robot {self.config['robot']} changed since the dataset was made")
        self.skin = Skin.load(self.path / "skin.npz", robot=self.robot)
        if verify:
            for shard in self.manifest["shards"]:
                _check_shard(self.path, shard)

    @property
    def n_pairs(self) -> int:
        return sum(s["n_pairs"] for s in self.manifest["shards"])

    @property
    def mixture(self) -> IntervalMixture:
        """The interval mixture the dataset's pairs were drawn with."""
        return IntervalMixture.from_dict(self.config["mixture"])

    def split(self, name: str) -> SplitData:
        """States and pairs of split ``name`` ("train", "val" or "test")."""
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r}; splits are {', '.join(SPLITS)}")
        code = SPLITS.index(name)
        qs, pairs, intervals, ms, ids = [], [], [], [], []
        offset = 0
        for shard in self.manifest["shards"]:
            path = self.path / shard["file"]
            try:
                with np.load(path) as data:
                    split, q, p = data["split"], data["q"], data["pairs"]
                    m = data["morphology"] if "morphology" in data.files else None
                    tid = data["traversal_id"]
            except Exception as exc:
                raise DatasetError(f"shard {path} cannot be read ({type(exc).__name__}: {exc})") from exc
            rows = np.flatnonzero(split == code)
            steps = q.shape[1]
            new_row = np.full(len(split), -1)
            new_row[rows] = np.arange(len(rows))
            p = p[np.isin(p[:, 0], rows)]
            base = offset + new_row[p[:, 0]].astype(np.int64) * steps
            pairs.append(np.stack([base + p[:, 1], base + p[:, 2]], axis=1))
            intervals.append(p[:, 2] - p[:, 1])
            qs.append(q[rows].reshape(-1, q.shape[2]))
            if m is not None:
                ms.append(m[rows].reshape(-1, *m.shape[2:]))
            ids.append(tid[rows])
            offset += len(rows) * steps
        return SplitData(
            q=np.concatenate(qs).astype(np.float32),
            pairs=np.concatenate(pairs).astype(np.int64),
            interval=np.concatenate(intervals).astype(np.int64),
            morphology=np.concatenate(ms) if ms else None,
            traversal_id=np.concatenate(ids),
        )
