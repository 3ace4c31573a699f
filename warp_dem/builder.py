"""ModelBuilder: collect particles, materials and walls on the host, then finalize on a device."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .errors import checked_points, checked_radii, require, warn_unless
from .materials import Material, mix_particles, mix_wall
from .model import NUMPY_TYPES, PAIR_COLUMNS, SCALAR_TYPES, WALL_MESH, WALL_PLANE, WALL_RECT, Model, WallSpec, vec3_type

#: Smallest altitude / longest edge of a mesh wall's triangle [-] (see :meth:`ModelBuilder.add_mesh_wall`).
MIN_TRIANGLE_ASPECT = 1e-5
#: Largest |coordinate| of a wall's geometry [m]: products of lengths stay finite, and float32 holds it.
MAX_WALL_COORDINATE = 1e15


def _vec3(value, name):
    v = np.array(value, dtype=np.float64).reshape(-1)  # a copy: the caller's array may change after
    require(v.shape == (3,) and np.all(np.isfinite(v)), name, value, "a finite 3-vector")
    return v


def _wall_vec3(value, name, unit="m"):
    """:func:`_vec3` of a wall's geometry or velocity, within +-MAX_WALL_COORDINATE (in ``unit``)."""
    v = _vec3(value, name)
    require(np.all(np.abs(v) <= MAX_WALL_COORDINATE), name, value,
            f"a 3-vector within +-{MAX_WALL_COORDINATE:g}" + (f" {unit}" if unit else ""))
    return v


def _lone_slivers(vertices, triangles, area) -> np.ndarray:
    """Indices of the mesh's slivers (smallest altitude below MIN_TRIANGLE_ASPECT of the longest edge) that share no
    edge with a triangle that is not one.

    Warp's closest-point query misses a sliver whose altitude is below about 1e-6 of its longest edge (the limit has
    a margin of 10). Where the sliver borders a proper triangle, the query finds that one, a sliver's width away (a
    CAD mesh's T-junction slivers); a sliver on its own lets the particles through. Vertices at the same position
    count as one (an STL lists each triangle's own).
    """
    edge_len = np.stack([np.linalg.norm(vertices[triangles[:, (k + 1) % 3]] - vertices[triangles[:, k]], axis=1)
                         for k in range(3)], axis=1)
    thin = 2.0 * area < MIN_TRIANGLE_ASPECT * edge_len.max(axis=1) ** 2
    if not thin.any():
        return np.zeros(0, dtype=np.int64)
    _, same = np.unique(vertices, axis=0, return_inverse=True)
    tri = same.reshape(-1)[triangles]
    edges = np.sort(np.stack([tri, np.roll(tri, -1, axis=1)], axis=2), axis=2)  # [T, 3, 2]
    proper = {tuple(e) for e in edges[~thin].reshape(-1, 2).tolist()}
    return np.array([k for k in np.flatnonzero(thin) if not any(tuple(e) in proper for e in edges[k].tolist())],
                    dtype=np.int64)


def _wall_flags(cohesive, name):
    """The ``cohesive`` and ``name`` of a wall, checked (a bool, a string)."""
    require(isinstance(cohesive, (bool, np.bool_)), "cohesive", cohesive, "True or False")
    require(isinstance(name, str), "name", name, "a string")
    return bool(cohesive), name


def warp_device(device, name="device"):
    """``wp.get_device(device)``, or ``ValueError`` naming ``name``, the device and the ones available."""
    try:
        return wp.get_device(device)
    except (RuntimeError, ValueError) as exc:
        raise ValueError(f"{name} {device!r} is not available ({exc}); valid: "
                         f"{', '.join(str(d) for d in wp.get_devices())}") from None


class ModelBuilder:
    """Collects a scene on the host; :meth:`finalize` creates the device arrays.

    Particles are added to the current world (see :meth:`begin_world`); all positions in m,
    velocities in m/s, angular velocities in rad/s.
    """

    def __init__(self):
        self._positions = []
        self._velocities = []
        self._omegas = []
        self._radii = []
        self._materials_of = []
        self._worlds = []
        self.materials: list[Material] = []
        self.walls: list[WallSpec] = []
        self.world = 0
        self._world_used = False

    @property
    def particle_count(self) -> int:
        return int(sum(len(r) for r in self._radii))

    def material_index(self, material: Material) -> int:
        """Index of ``material`` in the material table, adding it if new."""
        require(isinstance(material, Material), "material", material, "a warp_dem.Material")
        for k, m in enumerate(self.materials):
            if m == material:
                return k
        self.materials.append(material)
        return len(self.materials) - 1

    def add_material_row(self, material: Material) -> int:
        """Add ``material`` as a row of its own, even where an equal one is in the table, and return its index (pass
        it to :meth:`add_particles`). The particle-wall table has a row per particle material: grains of equal
        materials in worlds that meet different walls need rows of their own."""
        require(isinstance(material, Material), "material", material, "a warp_dem.Material")
        self.materials.append(material)
        return len(self.materials) - 1

    def begin_world(self) -> int:
        """Start a new independent world; particles added next belong to it. Returns its index.

        The first call before any particle starts world 0 (particles added without it are in world 0
        too); every later call starts the next world, so the k-th call returns k - 1. A world left
        without particles is refused by :meth:`finalize`.
        """
        if self._world_used:
            self.world += 1
        self._world_used = True
        return self.world

    def add_particle(self, position, radius, material, velocity=(0.0, 0.0, 0.0),
                     angular_velocity=(0.0, 0.0, 0.0)) -> int:
        """Add one sphere. Returns its index.

        Args:
            position: Centre [m], 3-vector.
            radius: Radius [m], > 0.
            material: :class:`Material`.
            velocity: Initial velocity [m/s].
            angular_velocity: Initial angular velocity [rad/s].
        """
        ids = self.add_particles([position], [radius], material, velocities=[velocity],
                                 angular_velocities=[angular_velocity])
        return int(ids[0])

    @staticmethod
    def _per_particle(values, n, name, unit):
        """``values`` as an [n, 3] array (None: zeros), or ``ValueError`` naming ``name`` and the shape."""
        if values is None:
            return np.zeros((n, 3))
        arr = np.array(values, dtype=np.float64)
        require(arr.shape == (n, 3) or (n == 1 and arr.shape == (3,)), f"{name}.shape", arr.shape,
                f"({n}, 3), one vector per position {unit}")
        return arr.reshape(n, 3)

    def add_particles(self, positions, radii, material, velocities=None, angular_velocities=None):
        """Add many spheres of one material. Returns their indices, shape [n].

        Args:
            positions: Centres [m], shape [n, 3].
            radii: Radii [m], shape [n] or a scalar, all > 0.
            material: :class:`Material`, or a row index of the material table (from :meth:`add_material_row`).
            velocities: Initial velocities [m/s], shape [n, 3], or None for rest.
            angular_velocities: Initial angular velocities [rad/s], shape [n, 3], or None.
        """
        row = None
        if isinstance(material, (int, np.integer)) and not isinstance(material, bool):
            require(0 <= material < len(self.materials), "material", material,
                    f"a Material or a row index in [0, {len(self.materials)})")
            row, material = int(material), self.materials[int(material)]
        pos = np.array(positions, dtype=np.float64)  # copies, as every input taken in: the caller may reuse them
        pos = checked_points(pos.reshape(1, 3) if pos.shape == (3,) else pos, "positions")
        n = len(pos)
        rad = checked_radii(radii, n).copy()
        require(np.all(np.isfinite(pos)), "positions", "non-finite values", "finite coordinates [m]")
        bad = ~(np.isfinite(rad) & (rad > 0))
        require(not bad.any(), "radius", rad[bad][:1].tolist() if bad.any() else None, "> 0 m")
        if n:
            warn_unless(float(rad.max()) <= 0.5, "radius", float(rad.max()), "<= 0.5 m",
                        "radii and positions are in m (2 mm = 0.002 m)", stacklevel=3)
        vel = self._per_particle(velocities, n, "velocities", "[m/s]")
        om = self._per_particle(angular_velocities, n, "angular_velocities", "[rad/s]")
        require(np.all(np.isfinite(vel)), "velocity", "non-finite values", "finite [m/s]")
        require(np.all(np.isfinite(om)), "angular_velocity", "non-finite values", "finite [rad/s]")
        require(not isinstance(material, Material) or math.isfinite(material.young_modulus),
                "material.young_modulus", getattr(material, "young_modulus", None),
                "finite [Pa] for particles (inf, rigid, is for walls: two rigid particles would exert no force)")
        mat = self.material_index(material) if row is None else row
        start = self.particle_count
        self._positions.append(pos)
        self._velocities.append(vel)
        self._omegas.append(om)
        self._radii.append(rad)
        self._materials_of.append(np.full(n, mat, dtype=np.int32))
        self._worlds.append(np.full(n, self.world, dtype=np.int32))
        self._world_used = True
        return np.arange(start, start + n)

    def add_plane(self, point, normal, material, velocity=(0.0, 0.0, 0.0), cohesive=True, name="") -> int:
        """Add an infinite plane wall; particles live on the side ``normal`` points to. Returns its index.

        Args:
            point: A point on the plane [m].
            normal: Plane normal (normalised here).
            material: Wall :class:`Material` (friction, rolling friction and restitution of
                particle-wall contacts come from it).
            velocity: Prescribed translation velocity [m/s].
            cohesive: Whether the law's cohesion acts on this wall.
        """
        cohesive, name = _wall_flags(cohesive, name)
        n = _wall_vec3(normal, "normal", unit="")
        length = np.linalg.norm(n)
        require(length > 0, "normal", normal, "a non-zero 3-vector")
        self.walls.append(WallSpec(WALL_PLANE, self.material_index(material), _wall_vec3(point, "point"),
                                   n / length, _wall_vec3(velocity, "velocity", "m/s"), cohesive=cohesive, name=name))
        return len(self.walls) - 1

    def add_rect_wall(self, origin, edge_u, edge_v, material, velocity=(0.0, 0.0, 0.0), cohesive=True,
                      name="") -> int:
        """Add a rectangular wall: the points ``origin + a edge_u + b edge_v``, a, b in [0, 1]. Returns its
        index.

        The contact is the mesh wall's of the same two triangles (two-sided, one contact at the closest
        point), computed in closed form in the working precision instead of by a mesh query: faster on
        a GPU, where the query's tree walk is the longest chain of a wall contact.

        Args:
            origin: A corner [m].
            edge_u, edge_v: The two edges from that corner [m]: non-zero and perpendicular (to 1e-9 of
                their lengths' product).
            material: Wall :class:`Material`.
            velocity: Prescribed translation velocity [m/s].
            cohesive: Whether the law's cohesion acts on this wall.
        """
        cohesive, name = _wall_flags(cohesive, name)
        o, u, v = (_wall_vec3(a, name_) for a, name_ in ((origin, "origin"), (edge_u, "edge_u"), (edge_v, "edge_v")))
        lu, lv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
        require(lu > 0, "edge_u", edge_u, "a non-zero 3-vector")
        require(lv > 0, "edge_v", edge_v, "a non-zero 3-vector")
        require(abs(float(np.dot(u, v))) <= 1e-9 * lu * lv, "edge_v", edge_v,
                f"perpendicular to edge_u={u.tolist()} (|u.v| <= 1e-9 |u||v|)")
        normal = np.cross(u, v) / (lu * lv)
        corners = np.array([o, o + u, o + u + v, o + v])
        self.walls.append(WallSpec(WALL_RECT, self.material_index(material), o, normal,
                                   _wall_vec3(velocity, "velocity", "m/s"),
                                   vertices=corners, triangles=np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32),
                                   edges=np.array([u, v]), cohesive=cohesive, name=name))
        return len(self.walls) - 1

    def add_mesh_wall(self, vertices, triangles, material, velocity=(0.0, 0.0, 0.0), cohesive=True,
                      name="") -> int:
        """Add a triangle-mesh wall. Returns its index.

        A particle makes at most one contact with one mesh wall (at the closest point), so build
        concave shapes (a box) from several mesh walls, one per face. The mesh is float32 in every
        precision (Warp's meshes hold float32 vertices): in a float64 model the contact distance carries
        their float32 rounding; :meth:`add_plane` and :meth:`add_rect_wall` are exact in the working precision.

        Args:
            vertices: Vertex positions [m], shape [V, 3].
            triangles: Vertex indices, shape [T, 3].
            material: Wall :class:`Material`.
            velocity: Prescribed translation velocity [m/s].
            cohesive: Whether the law's cohesion acts on this wall.
        """
        cohesive, name = _wall_flags(cohesive, name)
        v = np.array(vertices, dtype=np.float64)
        require(v.ndim == 2 and v.shape[1] == 3 and len(v) >= 3 and np.all(np.isfinite(v)), "vertices",
                f"shape {v.shape}" if np.all(np.isfinite(v)) else "non-finite values", "[V >= 3, 3] finite [m]")
        require(np.all(np.abs(v) <= MAX_WALL_COORDINATE), "vertices", f"|coordinate| up to {np.abs(v).max():g}",
                f"within +-{MAX_WALL_COORDINATE:g} m")
        t = np.array(triangles)
        require(t.ndim == 2 and t.shape[1] == 3 and len(t) >= 1, "triangles", f"shape {t.shape}", "[T >= 1, 3]")
        require(t.dtype.kind in "iu" or (t.dtype.kind == "f" and np.all(t == np.round(t))), "triangles",
                f"dtype {t.dtype}", "integer vertex indices")
        t = t.astype(np.int64)
        require(t.min() >= 0 and t.max() < len(v), "triangles", f"indices in [{t.min()}, {t.max()}]",
                f"[0, {len(v) - 1}]")
        # A zero-area face has no normal: the contact on it would push with no force.
        area = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
        extent = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
        flat = np.flatnonzero(area <= 1e-12 * extent**2)
        require(not len(flat), f"triangles[{flat[0] if len(flat) else 0}]", t[flat[0]].tolist() if len(flat) else None,
                "three distinct, non-collinear vertices (area > 1e-12 of the mesh's squared extent)")
        sliver = _lone_slivers(v, t, area)
        require(not len(sliver), f"triangles[{sliver[0] if len(sliver) else 0}]",
                t[sliver[0]].tolist() if len(sliver) else None,
                f"a triangle whose smallest altitude is >= {MIN_TRIANGLE_ASPECT:g} of its longest edge, or one that "
                "shares an edge with such a triangle (a thinner one on its own is invisible to the contact search: "
                "particles pass through it; remesh it or drop it)")
        self.walls.append(WallSpec(WALL_MESH, self.material_index(material), np.zeros(3), np.array([0.0, 0, 1]),
                                   _wall_vec3(velocity, "velocity", "m/s"), vertices=v, triangles=t.astype(np.int32),
                                   cohesive=cohesive, name=name))
        return len(self.walls) - 1

    def finalize(self, device=None, precision="float32") -> Model:
        """Create the device arrays.

        Args:
            device: Warp device (e.g. "cpu", "cuda:0"); None uses Warp's default.
            precision: "float32" (default) or "float64" for every particle array and kernel.
        """
        require(precision in SCALAR_TYPES, "precision", precision, "'float32' or 'float64'")
        require(self.particle_count > 0, "particle_count", 0, ">= 1 particle")
        device = warp_device(device)
        np_t = NUMPY_TYPES[precision]
        scalar = SCALAR_TYPES[precision]
        vec3 = vec3_type(scalar)
        pos = np.concatenate(self._positions)
        vel = np.concatenate(self._velocities)
        om = np.concatenate(self._omegas)
        rad = np.concatenate(self._radii)
        mat = np.concatenate(self._materials_of)
        world = np.concatenate(self._worlds)
        require(np.all(np.diff(world) >= 0), "world", "interleaved", "particles of a world added together")
        empty = sorted(set(range(self.world + 1)) - set(np.unique(world).tolist()))
        require(not empty, "world", f"{empty[0]} has no particles" if empty else None,
                "every world begun with begin_world() holds particles")
        density = np.array([self.materials[k].density for k in mat])
        mass = density * (4.0 / 3.0) * math.pi * rad**3
        inertia = 0.4 * mass * rad**2
        with np.errstate(over="ignore", divide="ignore", under="ignore"):
            cast = (("positions [m]", pos, False), ("velocities [m/s]", vel, False), ("mass [kg]", mass, True),
                    ("1/mass [1/kg]", 1.0 / mass, False), ("1/inertia [1/(kg m^2)]", 1.0 / inertia, False))
            for what, values, positive in cast:  # finite in float64 (checked) but maybe not in float32
                as_t = values.astype(np_t)
                require(np.all(np.isfinite(as_t)) and (not positive or np.all(as_t > 0)), "particle " + what,
                        "values outside the precision's range", f"finite (and masses > 0) in {precision}: "
                        "use precision='float64' or SI values of a sensible size")
        m_count = len(self.materials)
        w_count = len(self.walls)
        pair = np.zeros((m_count, m_count, PAIR_COLUMNS))
        for a in range(m_count):
            for b in range(m_count):
                if math.isinf(self.materials[a].young_modulus) and math.isinf(self.materials[b].young_modulus):
                    continue  # two rigid (wall) materials never meet in a contact
                p = mix_particles(self.materials[a], self.materials[b])
                pair[a, b] = (p.young_modulus, p.shear_modulus, p.beta, p.friction, p.rolling_friction)
        wall = np.zeros((m_count, max(w_count, 1), PAIR_COLUMNS))
        for a in range(m_count):
            for k, spec in enumerate(self.walls):
                wall_mat = self.materials[spec.material]
                if math.isinf(self.materials[a].young_modulus) and math.isinf(wall_mat.young_modulus):
                    continue
                p = mix_wall(self.materials[a], self.materials[spec.material])
                wall[a, k] = (p.young_modulus, p.shear_modulus, p.beta, p.friction, p.rolling_friction)

        meshes = []
        mesh_ids = np.zeros(max(w_count, 1), dtype=np.uint64)
        for k, spec in enumerate(self.walls):
            if spec.kind == WALL_MESH:
                mesh = wp.Mesh(points=wp.array(spec.vertices.astype(np.float32), dtype=wp.vec3, device=device),
                               indices=wp.array(spec.triangles.reshape(-1), dtype=wp.int32, device=device))
                meshes.append(mesh)
                mesh_ids[k] = mesh.id
        w_kind = np.array([s.kind for s in self.walls] or [0], dtype=np.int32)
        w_point = np.array([s.point for s in self.walls] or [np.zeros(3)])
        w_normal = np.array([s.normal for s in self.walls] or [np.array([0, 0, 1.0])])
        w_edges = np.zeros((max(w_count, 1), 2, 3))
        for k, spec in enumerate(self.walls):
            if spec.kind == WALL_RECT:
                w_edges[k] = spec.edges
        w_coh = np.array([int(s.cohesive) for s in self.walls] or [0], dtype=np.int32)

        def arr(x, dtype):
            return wp.array(x, dtype=dtype, device=device)

        return Model(
            device=device, precision=precision, particle_count=len(rad), world_count=int(world.max()) + 1,
            materials=list(self.materials), walls=list(self.walls),
            initial_positions=pos, initial_velocities=vel, initial_angular_velocities=om,
            radius_host=rad, mass_host=mass, material_host=mat, world_host=world,
            particle_radius=arr(rad.astype(np_t), scalar), particle_mass=arr(mass.astype(np_t), scalar),
            particle_inv_mass=arr((1.0 / mass).astype(np_t), scalar),
            particle_inv_inertia=arr((1.0 / inertia).astype(np_t), scalar),
            particle_material=arr(mat, wp.int32), particle_world=arr(world, wp.int32),
            pair_table=arr(pair.reshape(-1).astype(np_t), scalar),
            wall_table=arr(wall.reshape(-1).astype(np_t), scalar),
            wall_kind=arr(w_kind, wp.int32), wall_mesh=arr(mesh_ids, wp.uint64),
            wall_point=arr(w_point.astype(np_t), vec3), wall_normal=arr(w_normal.astype(np_t), vec3),
            wall_edges=arr(w_edges.reshape(-1, 3).astype(np_t), vec3),
            wall_cohesive=arr(w_coh, wp.int32), meshes=meshes,
        )
