"""Settings of the Newton scene: ``SceneConfig`` (table, MP contact, time step, solver) and the objects on the table."""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass, field

import numpy as np

OBJECT_KINDS = ("box", "cylinder")
SOLVERS = ("steel", "xpbd")
#: Solver iterations per substep when a ``SceneConfig`` does not name them.
DEFAULT_SOLVER_ITERATIONS = {"steel": 12, "xpbd": 4}
CONTACT_METHODS = ("all_pairs", "grid")


class SceneError(RuntimeError):
    """The simulation became invalid (a robot command or an object's state non-finite, or an object too fast)."""


@dataclass
class ObjectSpec:
    """A rigid object on the table.

    Attributes:
        name: Unique name.
        kind: ``"box"`` or ``"cylinder"`` (axis vertical).
        size: Box: full extents ``(x, y, z)`` [m]; cylinder: ``(radius, height)`` [m].
        position: ``(x, y)`` to rest on the table, or ``(x, y, z)`` of the centre [m] (at or above the table top).
        yaw: Rotation about the vertical axis [rad].
        mass: [kg].
        friction: Coulomb coefficient against the table, other objects and the MPs.
    """

    name: str
    kind: str
    size: tuple
    position: tuple
    yaw: float = 0.0
    mass: float = 0.5
    friction: float = 0.5

    @property
    def half_height(self) -> float:
        """Half the vertical extent [m]."""
        return float(self.size[2] if self.kind == "box" else self.size[1]) / 2.0

    @property
    def volume(self) -> float:
        """[m^3]."""
        if self.kind == "box":
            return float(np.prod(self.size))
        radius, height = self.size
        return math.pi * float(radius) ** 2 * float(height)

    @property
    def bounding_radius(self) -> float:
        """Radius of the sphere about the centre that holds the object [m]."""
        half = np.asarray(self.size, dtype=np.float64) / 2.0
        if self.kind == "box":
            return float(np.linalg.norm(half))
        return float(math.hypot(self.size[0], half[1]))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the object for an unknown kind or a bad size, mass or friction."""
        if self.kind not in OBJECT_KINDS:
            raise ValueError(f"object {self.name!r}: unknown kind {self.kind!r}; expected one of {OBJECT_KINDS}")
        n = 3 if self.kind == "box" else 2
        size = np.asarray(self.size, dtype=np.float64).reshape(-1)
        if size.shape != (n,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            what = "full extents (x, y, z)" if self.kind == "box" else "(radius, height)"
            raise ValueError(
                f"object {self.name!r}: {self.kind} size must be {n} positive lengths {what}, got {self.size}"
            )
        pos = np.asarray(self.position, dtype=np.float64).reshape(-1)
        if pos.shape not in ((2,), (3,)) or not np.all(np.isfinite(pos)):
            raise ValueError(f"object {self.name!r}: position must be (x, y) or (x, y, z) [m], got {self.position}")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"object {self.name!r}: mass must be positive [kg], got {self.mass}")
        if not (np.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"object {self.name!r}: friction must be >= 0, got {self.friction}")
        if not np.isfinite(self.yaw):
            raise ValueError(f"object {self.name!r}: yaw must be finite, got {self.yaw}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ObjectSpec:
        return cls(**{**d, "size": tuple(d["size"]), "position": tuple(d["position"])})


@dataclass
class SceneConfig:
    """Everything that sets up the scene's physics; the same for every world. Lengths [m], forces [N], times [s].

    Attributes:
        table_height: Height of the table top.
        table_center: ``(x, y)`` of the table top's centre.
        table_size: Table ``(depth x, width y, thickness)``.
        table_friction: Coulomb coefficient of the table top (and the floor).
        mp_radius: Radius of each MP sphere.
        control_dt: Simulated time per control step (``Scene.step``).
        substeps: Solver steps per control step.
        collide_every: Substeps between Newton's collision passes (object-table and object-object contacts):
            1 (default) every substep; ``substeps``: once per control step, at its start. The MP contacts are
            found every substep either way.
        contact_stiffness: Normal stiffness per MP [N/m]. The MP forces are explicit: keep
            ``sim_dt * sqrt(n * contact_stiffness / m)`` well below 2 for ``n`` MPs pressing an object of mass ``m``.
        contact_damping: Normal and tangential damping per MP [N s/m]; acts on the MP velocity ``ΔM / control_dt``.
        friction_stiffness: Stick stiffness of the MP friction spring per MP [N/m] (None: ``contact_stiffness``).
        contact: ``"all_pairs"`` (default): each MP tests its world's contact shapes (a fixed launch, capturable in
            a CUDA graph); ``"grid"``: a hash grid over the MPs as broad phase (eager only; its step counter is a
            launch argument). Both apply the same law; they sum the forces in another order.
        solver: ``"steel"`` (``SolverSteel``, default) or ``"xpbd"`` (``SolverXPBD``: faster, static friction creeps).
        solver_iterations: Solver iterations per substep (None: 12 for Steel, 4 for XPBD).
        solver_options: Further keyword arguments of the solver's constructor (e.g. ``{"double_buffer": True}``).
        max_speed: Largest allowed object speed [m/s]; beyond it ``Scene.check`` raises ``SceneError``.
        max_angular_speed: Largest allowed object angular speed [rad/s].
    """

    table_height: float = 0.75
    table_center: tuple[float, float] = (0.45, 0.0)
    table_size: tuple[float, float, float] = (0.5, 1.0, 0.05)
    table_friction: float = 0.5
    mp_radius: float = 0.01
    control_dt: float = 0.01
    substeps: int = 5
    collide_every: int = 1
    contact_stiffness: float = 2000.0
    contact_damping: float = 5.0
    friction_stiffness: float | None = None
    contact: str = "all_pairs"
    solver: str = "steel"
    solver_iterations: int | None = None
    solver_options: dict = field(default_factory=dict)
    max_speed: float = 8.0
    max_angular_speed: float = 100.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first setting out of range."""
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; expected one of {SOLVERS}")
        if self.contact not in CONTACT_METHODS:
            raise ValueError(f"unknown contact method {self.contact!r}; expected one of {CONTACT_METHODS}")
        if self.solver_iterations is not None and int(self.solver_iterations) < 1:
            raise ValueError(f"solver_iterations must be >= 1, got {self.solver_iterations}")
        for name in ("table_height", "mp_radius", "control_dt", "contact_stiffness", "max_speed", "max_angular_speed"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if not (np.isfinite(self.contact_damping) and self.contact_damping >= 0):
            raise ValueError(f"contact_damping must be >= 0, got {self.contact_damping}")
        if self.friction_stiffness is not None and not (
            np.isfinite(self.friction_stiffness) and self.friction_stiffness >= 0
        ):
            raise ValueError(f"friction_stiffness must be >= 0, got {self.friction_stiffness}")
        if int(self.substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if int(self.collide_every) < 1:
            raise ValueError(
                f"collide_every must be >= 1 (substeps between collision passes), got {self.collide_every}"
            )
        if len(self.table_center) != 2 or len(self.table_size) != 3 or min(self.table_size) <= 0:
            raise ValueError(f"table_center must be (x, y) and table_size 3 positive lengths, got {self.table_size}")

    @property
    def sim_dt(self) -> float:
        """Solver step [s]."""
        return self.control_dt / int(self.substeps)

    @property
    def iterations(self) -> int:
        """Solver iterations per substep, resolved."""
        return int(self.solver_iterations or DEFAULT_SOLVER_ITERATIONS[self.solver])

    @property
    def stick_stiffness(self) -> float:
        """Friction spring stiffness per MP, resolved [N/m]."""
        return float(self.contact_stiffness if self.friction_stiffness is None else self.friction_stiffness)

    def fast(self) -> SceneConfig:
        """The one-world speed setting: 2 solver substeps and Newton's collision pass once per control step. The
        physics tests hold with it (static friction a little softer: a box held at 90% of its friction limit moves
        13 um instead of 1.3 um)."""
        return dataclasses.replace(self, substeps=2, collide_every=2)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_solver(model, config: SceneConfig):
    """The Newton solver of a scene: ``SolverSteel`` or ``SolverXPBD`` with ``config.iterations`` per step and
    ``config.solver_options``.

    Raises:
        ValueError: An option its constructor does not take.
    """
    import newton

    cls = newton.solvers.SolverSteel if config.solver == "steel" else newton.solvers.SolverXPBD
    options = dict(config.solver_options or {})
    known = set(inspect.signature(cls.__init__).parameters) - {"self", "model", "iterations"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"{cls.__name__} has no option(s) {unknown}; it takes {sorted(known)}")
    return cls(model, iterations=config.iterations, **options)
