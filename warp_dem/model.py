"""Model: the static description of a scene on a device (particles, materials, walls)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import warp as wp

SCALAR_TYPES = {"float32": wp.float32, "float64": wp.float64}
NUMPY_TYPES = {"float32": np.float32, "float64": np.float64}

WALL_PLANE = 0
WALL_MESH = 1
WALL_RECT = 2
WALL_KINDS = (WALL_PLANE, WALL_MESH, WALL_RECT)

# Per-pair property columns in Model.pair_table / Model.wall_table.
PAIR_E, PAIR_G, PAIR_BETA, PAIR_MU, PAIR_MU_R = range(5)
PAIR_COLUMNS = 5


def vec3_type(scalar):
    """The Warp 3-vector type of a scalar type."""
    return wp.types.vector(3, dtype=scalar)


@dataclass
class WallSpec:
    """Host description of one wall (plane, rectangle or triangle mesh)."""

    kind: int
    material: int
    point: np.ndarray  # plane point or rectangle corner [m]
    normal: np.ndarray  # unit normal (a plane's: the side the particles are on)
    velocity: np.ndarray  # initial translation velocity [m/s]
    vertices: np.ndarray | None = None  # mesh vertices [m], shape [V, 3] (a rectangle's corners, for export)
    triangles: np.ndarray | None = None  # mesh triangles, shape [T, 3]
    edges: np.ndarray | None = None  # rectangle edge vectors u, v [m] from ``point``, shape [2, 3]
    cohesive: bool = True
    name: str = ""


#: The model's device arrays with one entry per particle.
MODEL_PARTICLE_ARRAYS = ("particle_radius", "particle_mass", "particle_inv_mass", "particle_inv_inertia",
                         "particle_material", "particle_world")


@dataclass
class Model:
    """Static arrays of a scene on one device, built by :class:`warp_dem.ModelBuilder`.

    Attributes:
        device: Warp device.
        precision: ``"float32"`` or ``"float64"``.
        particle_count: N.
        world_count: Number of independent worlds (batched copies); particles of different worlds
            never interact.
        particle_radius: Radius [m], shape [N].
        particle_mass: Mass [kg], shape [N].
        particle_inv_mass: 1/mass [1/kg], shape [N].
        particle_inv_inertia: 1/(2/5 m R^2) [1/(kg m^2)], shape [N].
        particle_material: Material index, shape [N] int32.
        particle_world: World index, shape [N] int32.
        pair_table: Mixed particle-particle properties, shape [M*M*5] (see PAIR_* columns).
        wall_table: Mixed particle-wall properties, shape [M*W*5].
        wall_kind, wall_point, wall_normal: Per wall (:data:`WALL_PLANE`, :data:`WALL_MESH`,
            :data:`WALL_RECT`), the plane point or rectangle corner [m] and the unit normal, shape [W].
        wall_edges: A rectangle's edge vectors u, v [m] at [2 w] and [2 w + 1] (zero for the other
            kinds), shape [2 W].
        walls: Host descriptions of the walls.
        device_order: None, or (a re-sorting simulator's own copy, see :meth:`warp_dem.Simulator.reorder`)
            the model index of the particle at each device index, shape [N] int64: the per-particle device
            arrays above are then in that order, the host arrays and initial state in the model's.
    """

    device: object
    precision: str
    particle_count: int
    world_count: int
    materials: list
    walls: list
    initial_positions: np.ndarray
    initial_velocities: np.ndarray
    initial_angular_velocities: np.ndarray
    radius_host: np.ndarray
    mass_host: np.ndarray
    material_host: np.ndarray
    world_host: np.ndarray
    particle_radius: wp.array = None
    particle_mass: wp.array = None
    particle_inv_mass: wp.array = None
    particle_inv_inertia: wp.array = None
    particle_material: wp.array = None
    particle_world: wp.array = None
    pair_table: wp.array = None
    wall_table: wp.array = None
    wall_kind: wp.array = None
    wall_mesh: wp.array = None
    wall_point: wp.array = None
    wall_normal: wp.array = None
    wall_edges: wp.array = None
    wall_cohesive: wp.array = None
    meshes: list = field(default_factory=list)
    device_order: np.ndarray = None

    def in_model_order(self) -> Model:
        """This model with every per-particle device array in the model's particle order: itself where it
        is already (:attr:`device_order` None), else a copy (a simulator built on it starts consistent)."""
        if self.device_order is None:
            return self
        back = np.argsort(self.device_order)  # device index of each model index
        arrays = {name: getattr(self, name) for name in MODEL_PARTICLE_ARRAYS}
        return dataclasses.replace(self, device_order=None, **{
            name: wp.array(a.numpy()[back], dtype=a.dtype, device=a.device) for name, a in arrays.items()})

    @property
    def scalar(self):
        """Warp scalar type of the model's floating-point arrays."""
        return SCALAR_TYPES[self.precision]

    @property
    def vec3(self):
        """Warp 3-vector type matching :attr:`scalar`."""
        return vec3_type(self.scalar)

    @property
    def wall_count(self) -> int:
        return len(self.walls)

    @property
    def wall_kinds(self) -> tuple:
        """The wall kinds present, sorted (the kernels compile only their geometry)."""
        return tuple(sorted({int(spec.kind) for spec in self.walls}))

    @property
    def material_count(self) -> int:
        return len(self.materials)

    def world_slices(self):
        """Index range [start, stop) of each world's particles (worlds are contiguous)."""
        starts = np.searchsorted(self.world_host, np.arange(self.world_count), side="left")
        stops = np.searchsorted(self.world_host, np.arange(self.world_count), side="right")
        return list(zip(starts.tolist(), stops.tolist()))
