"""Checkpoint and restart: the whole run in one ``.npz`` file, resumed bit for bit.

A checkpoint holds everything needed to rebuild the simulator and continue it exactly:

* the model: host particle arrays (radius, mass, material, world, initial state), the device
  arrays exactly as the kernels read them, materials as dicts, wall specs (with mesh vertices and
  triangles);
* the law (as a dict), the time step, gravity, skin, capacities and the other constructor options;
* every evolving device array (:meth:`Simulator.state_arrays`: positions, velocities, angular
  velocities, forces and torques, the CSR neighbour lists with tangential and rolling springs and
  bridge states, wall slots, wall offsets and velocities, counters, health state) and the step
  count;
* registered objects (:meth:`Simulator.register_state`, e.g. recorders) and user ``extra``
  arrays and ``meta``.

The file is written to a temporary name in the same directory, flushed to disk and renamed over
the target (``os.replace``), so a crash never leaves a half-written checkpoint. On reading, the
format name and version, the manifest of array names, dtypes and shapes, a SHA-256 checksum of
all array bytes and the particle count are checked; anything wrong raises :class:`CheckpointError`
with what is wrong.

Typical use (what ``warp-dem ... --resume DIR`` does)::

    sim.monitors.append(PeriodicCheckpoint(os.path.join(run_dir, "checkpoint.npz"), every=5000))
    ...
    sim = wd.Simulator.load(os.path.join(run_dir, "checkpoint.npz"), device="cuda:0")
    sim.register_state("recorder", recorder)   # restores the recorder's buffers
    sim.step(remaining)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import zipfile

import numpy as np
import warp as wp

from .contacts import PAIR_ARRAYS
from .errors import is_real, is_whole, require, values_checked_already
from .laws import SJKR, ContactLaw, EasoBridge
from .materials import Material
from .model import MODEL_PARTICLE_ARRAYS, WallSpec

FORMAT = "warp_dem-checkpoint"
#: Version 2: pair bridge states may be BRIDGE_CLEARED (2), which version-1 readers would take for a bridge.
#: Version 3: the state may be in a re-sorting simulator's device order, given by ``sim/particle_index``, which
#: older readers ignore (they would load the particles' positions onto the wrong particles).
VERSION = 3
READS_VERSIONS = (1, 2, 3)  # a version-1 file holds bridge states 0 and 1 only, which mean the same here; files
# before version 3 have no sim/particle_index (the identity)
_META_KEY = "__meta__"
_COHESION_TYPES = {"SJKR": SJKR, "EasoBridge": EasoBridge}
_MODEL_HOST = ("radius_host", "mass_host", "material_host", "world_host", "initial_positions",
               "initial_velocities", "initial_angular_velocities")
_MODEL_DEVICE = ("particle_radius", "particle_mass", "particle_inv_mass", "particle_inv_inertia",
                 "particle_material", "particle_world", "pair_table", "wall_table", "wall_kind", "wall_point",
                 "wall_normal", "wall_edges", "wall_cohesive")
_MODEL_SINCE = {"wall_edges"}  # absent from older checkpoints (they have no rectangle walls): finalize's zeros
#: Per-particle arrays (or one-element placeholders) among _MODEL_DEVICE and _SIM_DEVICE, stored in model order.
_PARTICLE_ORDERED = frozenset(MODEL_PARTICLE_ARRAYS) | {"particle_liquid", "particle_theta"}
_SIM_DEVICE = ("particle_liquid", "particle_theta", "wall_theta", "world_strength")
#: State arrays that checkpoints written before them lack, with the value every entry then had.
_STATE_SINCE = {"world_frozen": 0}
#: What makes two walls the same wall for load_state (their position and speed are state: they move).
_WALL_IDENTITY = ("kind", "material", "cohesive", "name", "mesh")


class CheckpointError(ValueError):
    """A checkpoint file is corrupt, truncated, of another format version or of another scene."""


# ---------------------------------------------------------------------- law and materials as dicts
def law_to_dict(law: ContactLaw) -> dict:
    """A JSON-serialisable description of a :class:`ContactLaw`."""
    out = {}
    for f in dataclasses.fields(law):
        value = getattr(law, f.name)
        if dataclasses.is_dataclass(value):
            value = {"type": type(value).__name__, **dataclasses.asdict(value)}
        out[f.name] = value
    return out


def law_from_dict(data: dict) -> ContactLaw:
    """Inverse of :func:`law_to_dict`."""
    data = dict(data)
    coh = data.get("cohesion")
    if coh is not None:
        coh = dict(coh)
        kind = coh.pop("type")
        if kind not in _COHESION_TYPES:
            raise CheckpointError(f"unknown cohesion model {kind!r} in checkpoint")
        data["cohesion"] = _COHESION_TYPES[kind](**coh)
    return ContactLaw(**data)


def _json_number(value):
    """NumPy scalars and arrays in a checkpoint's header (meta, host_state) as JSON numbers and lists."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"Object of type {type(value).__name__} is not JSON serializable")


def _wall_to_dict(spec: WallSpec) -> dict:
    return {"kind": int(spec.kind), "material": int(spec.material), "point": spec.point.tolist(),
            "normal": spec.normal.tolist(), "velocity": spec.velocity.tolist(), "cohesive": bool(spec.cohesive),
            "name": spec.name, "mesh": spec.vertices is not None,
            **({"edges": np.asarray(spec.edges).tolist()} if spec.edges is not None else {})}


# ---------------------------------------------------------------------- writing
def _host(arr) -> np.ndarray:
    return arr.numpy() if isinstance(arr, wp.array) else np.asarray(arr)


def _per_particle(name, a, n) -> bool:
    """Whether stored array ``name`` holds one entry per particle (not an unused term's placeholder)."""
    return name in _PARTICLE_ORDERED and a.shape[:1] == (n,)


def _particle_host(sim, name, arr) -> np.ndarray:
    """Host copy of a device array, in the model's particle order if it is one of the per-particle ones."""
    a = _host(arr)
    return sim.to_model_order(a) if _per_particle(name, a, sim.model.particle_count) else a


def _checksum(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _config(sim) -> dict:
    return {
        "dt": sim.dt, "gravity": sim.gravity.tolist(), "skin": sim.skin, "check_interval": sim.check_interval,
        "pair_capacity": sim.contacts.capacity, "wall_slots": sim.contacts.wall_slots,
        "use_graphs": bool(sim.use_graphs or not sim.device.is_cuda), "health_interval": sim.health_interval,
        "overlap_limit": sim.health.overlap_limit, "energy_factor": sim.health.energy_factor,
        "bounds": None if sim.bounds is None else [b.tolist() for b in sim.bounds],
        "initial_overlap_limit": sim.initial_overlap_limit, "time_step_check": sim.time_step_check,
        "impact_speed": sim.impact_speed, "force_mode": sim.force_mode,
        "force_block_dim": sim.force_block_dim, "force_max_registers": sim.force_max_registers,
        "search_max_registers": sim.search_max_registers, "search_stage_width": sim.search_stage_width,
        "fast_math": sim.fast_math, "reorder_interval": sim.reorder_interval,
        "reorder_cell_size": sim.reorder_cell_size,
    }


def save(sim, path, *, extra=None, meta=None, arrays=None, step_count=None, particle_index=None) -> str:
    """Write ``sim`` to ``path`` atomically (see :meth:`Simulator.save`).

    Args:
        sim: The simulator.
        path: Target file [str or os.PathLike].
        extra: Optional dict of NumPy arrays.
        meta: Optional JSON-serialisable dict.
        arrays: Device arrays to store instead of the current state (the failure snapshot).
        step_count: Step count of ``arrays`` (default the current one).
        particle_index: The device order of ``arrays`` (model index of each device slot), shape [n]
            (default the current one; a snapshot taken before a re-sort has its own).

    Returns:
        The path written, as a str.
    """
    require(isinstance(path, (str, os.PathLike)), "path", path, "a file path")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    require(os.path.isdir(folder) and not os.path.isdir(path), "path", path,
            "a file in an existing directory (not a directory)")
    model = sim.model
    out = {}
    for name in _MODEL_HOST:
        out["model/" + name] = np.asarray(getattr(model, name))
    # Particle data of the model and the simulator in the model's order; the state arrays in the device's,
    # with the order (sim/particle_index) that _apply restores before loading them.
    for name in _MODEL_DEVICE:
        out["model/" + name] = _particle_host(sim, name, getattr(model, name))
    for k, spec in enumerate(model.walls):
        if spec.vertices is not None:
            out[f"wall/{k}/vertices"] = np.asarray(spec.vertices)
            out[f"wall/{k}/triangles"] = np.asarray(spec.triangles)
    for name in _SIM_DEVICE:
        out["sim/" + name] = _particle_host(sim, name, getattr(sim, name))
    order = sim.particle_index if particle_index is None else particle_index
    out["sim/particle_index"] = np.asarray(order, dtype=np.int64)
    if arrays is None:
        arrays = sim._checkpoint_arrays()
    for name, arr in arrays.items():
        out[("object/" if "/" in name else "state/") + name] = _host(arr)
    objects = {}
    for name, obj in sim._registered.items():
        host = obj.host_state() if callable(getattr(obj, "host_state", None)) else None
        objects[name] = {"host": host, "keys": sorted(k for k, a in obj.state_arrays().items()
                                                      if isinstance(a, wp.array))}
    if extra is not None:
        require(isinstance(extra, dict), "extra", type(extra).__name__, "a dict of NumPy arrays")
        for name, arr in extra.items():
            require(isinstance(name, str) and name, "extra key", name, "a non-empty string")
            value = np.asarray(arr)
            # An object array would be pickled, which read() refuses: the file would replace a good one unreadable.
            require(not value.dtype.hasobject, f"extra[{name!r}]", type(arr).__name__,
                    "an array of numbers, bools or strings (no Python objects)")
            out["extra/" + name] = value
    require(meta is None or isinstance(meta, dict), "meta", type(meta).__name__, "None or a JSON-serialisable dict")
    from . import __version__

    header = {
        "format": FORMAT, "version": VERSION, "warp_dem": __version__, "warp": wp.__version__,
        "precision": model.precision, "device": str(sim.device), "particle_count": model.particle_count,
        "world_count": model.world_count, "materials": [dataclasses.asdict(m) for m in model.materials],
        "walls": [_wall_to_dict(w) for w in model.walls], "law": law_to_dict(sim.law), "config": _config(sim),
        "step_count": int(sim.step_count if step_count is None else step_count), "objects": objects,
        "user": meta or {}, "manifest": {k: [str(v.dtype), list(v.shape)] for k, v in out.items()},
        "checksum": _checksum(out),
    }
    try:
        encoded = json.dumps(header, default=_json_number).encode()
    except (TypeError, ValueError):  # name the value at fault: the user's meta or an object's host_state
        for what, value in [("meta", meta), *((f"host_state() of registered object {name!r}", info["host"])
                                              for name, info in objects.items())]:
            try:
                json.dumps(value, default=_json_number)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{what} = {value!r} is out of range; valid: a JSON-serialisable dict ({exc})"
                                 ) from None
        raise
    out[_META_KEY] = np.frombuffer(encoded, dtype=np.uint8)
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **out)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


# ---------------------------------------------------------------------- reading
def read(path):
    """Read and validate a checkpoint. Returns (header dict, arrays dict of NumPy arrays)."""
    require(isinstance(path, (str, os.PathLike)), "path", path, "a file path")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    try:
        loaded = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path!r} is truncated or corrupt (not a readable .npz: {exc})") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):  # a plain .npy array
        raise CheckpointError(f"{path!r} is not a warp_dem checkpoint (a single NumPy array, not an .npz archive)")
    try:
        with loaded as f:
            arrays = {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise CheckpointError(f"checkpoint {path!r} is truncated or corrupt (not a readable .npz: {exc})") from None
    if _META_KEY not in arrays:
        raise CheckpointError(f"{path!r} is not a warp_dem checkpoint (no header)")
    try:
        header = json.loads(arrays.pop(_META_KEY).tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {path!r} has a corrupt header ({exc})") from None
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path!r} is not a warp_dem checkpoint (format {header.get('format')!r})")
    if header.get("version") not in READS_VERSIONS:
        raise CheckpointError(f"checkpoint {path!r} has format version {header.get('version')!r}; this warp_dem "
                              f"reads versions {', '.join(map(str, READS_VERSIONS))}")
    manifest = header.get("manifest", {})
    if set(manifest) != set(arrays):
        missing = sorted(set(manifest) - set(arrays))
        unexpected = sorted(set(arrays) - set(manifest))
        raise CheckpointError(f"checkpoint {path!r} does not match its manifest (missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]})")
    for name, (dtype, shape) in manifest.items():
        a = arrays[name]
        if str(a.dtype) != dtype or list(a.shape) != shape:
            raise CheckpointError(f"checkpoint {path!r}: array {name!r} is {a.dtype}{list(a.shape)}, the header "
                                  f"says {dtype}{shape}")
    if _checksum(arrays) != header.get("checksum"):
        raise CheckpointError(f"checkpoint {path!r} fails its checksum: the file was modified or damaged")
    n = header["particle_count"]
    for name in ("model/radius_host", "model/initial_positions", "state/x", "state/v", "state/w"):
        if name not in arrays or arrays[name].shape[0] != n:
            got = arrays[name].shape[0] if name in arrays else None
            raise CheckpointError(f"checkpoint {path!r}: {name!r} holds {got} particles, the header says {n}")
    return header, arrays


def _build_model(header, arrays, device):
    from .builder import ModelBuilder

    builder = ModelBuilder()
    materials = [Material(**m) for m in header["materials"]]
    # The rows as saved: a batch gives equal grains that meet other walls rows of their own (scenes.batch).
    rows = [builder.add_material_row(m) for m in materials]
    mat = arrays["model/material_host"]
    world = arrays["model/world_host"]
    pos, vel, om = (arrays["model/" + k] for k in ("initial_positions", "initial_velocities",
                                                    "initial_angular_velocities"))
    rad = arrays["model/radius_host"]
    n = len(rad)
    start = 0
    current_world = 0
    while start < n:
        stop = start + 1
        while stop < n and mat[stop] == mat[start] and world[stop] == world[start]:
            stop += 1
        while current_world < world[start]:
            builder.begin_world()
            current_world += 1
        builder.add_particles(pos[start:stop], rad[start:stop], rows[int(mat[start])],
                              velocities=vel[start:stop], angular_velocities=om[start:stop])
        start = stop
    for k, w in enumerate(header["walls"]):
        verts = arrays.get(f"wall/{k}/vertices") if w["mesh"] else None
        tris = arrays.get(f"wall/{k}/triangles") if w["mesh"] else None
        builder.walls.append(WallSpec(w["kind"], w["material"], np.array(w["point"]), np.array(w["normal"]),
                                      np.array(w["velocity"]), vertices=verts, triangles=tris,
                                      edges=np.array(w["edges"]) if "edges" in w else None,
                                      cohesive=w["cohesive"], name=w["name"]))
    model = builder.finalize(device, precision=header["precision"])
    # The kernels read exactly the saved arrays (also when a scene edited them after finalize).
    for name in _MODEL_HOST:
        setattr(model, name, arrays["model/" + name].copy())
    for name in _MODEL_DEVICE:
        if name in _MODEL_SINCE and "model/" + name not in arrays:
            continue
        _assign(getattr(model, name), arrays["model/" + name], "model/" + name)
    return model


def _assign(dst: wp.array, src: np.ndarray, name: str, grows=False):
    """Copy host ``src`` into device ``dst`` of the same shape; ``grows``: ``dst`` may be longer (a pair buffer
    grown past the saved capacity)."""
    expected = tuple(dst.shape) + tuple(getattr(dst.dtype, "_shape_", ()))
    if src.shape[1:] != expected[1:] or src.shape[0] > expected[0] or (not grows and src.shape[0] != expected[0]):
        raise CheckpointError(f"checkpoint array {name!r} has shape {src.shape}; this simulator needs {expected}")
    staged = wp.array(np.ascontiguousarray(src), dtype=dst.dtype, device=dst.device)
    wp.copy(dst, staged, count=src.shape[0])


def restore_object(name, obj, arrays, host_state):
    """Restore a registered object from its saved arrays (``arrays``: key -> NumPy).

    Objects with a ``load_state(arrays)`` method (e.g. :class:`warp_dem.metrics.Recorder`, whose
    buffers grow) restore themselves; otherwise each array of ``obj.state_arrays()`` is copied
    in place and must keep its saved shape.
    """
    if callable(getattr(obj, "load_state", None)):
        obj.load_state(arrays)
        if host_state is not None and callable(getattr(obj, "load_host_state", None)):
            obj.load_host_state(host_state)
        return
    targets = obj.state_arrays()
    for key, dst in targets.items():
        if not isinstance(dst, wp.array):
            continue
        if key not in arrays:
            raise CheckpointError(f"checkpoint has no array {key!r} for registered object {name!r}")
        src = arrays[key]
        if tuple(src.shape) != tuple(dst.numpy().shape):
            raise CheckpointError(f"checkpoint array {name}/{key} has shape {src.shape}; the object's is "
                                  f"{dst.numpy().shape}")
        _assign(dst, src, f"{name}/{key}")
    if host_state is not None and callable(getattr(obj, "load_host_state", None)):
        obj.load_host_state(host_state)


def _restride_wall_slots(arrays, n, saved, slots, sizes):
    """The saved wall-slot arrays (``state/contact_wall_*``, ``saved`` slots a particle) laid out for ``slots``
    slots a particle: each particle keeps its slots (sorted, free ones last), padded with free slots or cut
    where only free ones are cut. ``sizes``: key -> length of the simulator's array; its placeholders (one
    element: a term the law does not use) stay as they are."""
    walls = arrays["state/contact_wall_wall"].reshape(n, saved)
    used = int((walls >= 0).sum(axis=1).max(initial=0))
    if used > slots:
        raise CheckpointError(f"wall_slots={slots} is out of range for this checkpoint: a particle holds {used} "
                              f"wall contacts; valid: wall_slots >= {used}")
    out = dict(arrays)
    for key in [k for k in arrays if k.startswith("state/contact_wall_")]:
        old = arrays[key]
        if sizes.get(key) != n * slots or old.shape[0] != n * saved:  # a placeholder (also where n * slots is 1)
            continue
        rows = old.reshape(n, saved, *old.shape[1:])
        fill = -1 if key == "state/contact_wall_wall" else 0
        new = np.full((n, slots, *old.shape[1:]), fill, dtype=old.dtype)
        keep = min(saved, slots)
        new[:, :keep] = rows[:, :keep]
        out[key] = new.reshape(n * slots, *old.shape[1:])
    return out


def _apply(sim, header, arrays, keep=()):
    """Copy the checkpoint's state into ``sim``; ``keep``: names of _SIM_DEVICE arrays the caller set instead."""
    config = header["config"]
    capacity = int(config["pair_capacity"])
    if sim.contacts.capacity < capacity:
        sim.contacts.grow_pairs(capacity)
    n = sim.model.particle_count
    target = arrays.get("sim/particle_index")  # absent from checkpoints written before the re-sort existed
    target = np.arange(n) if target is None else np.asarray(target, dtype=np.int64)
    if target.shape != (n,) or not np.array_equal(np.sort(target), np.arange(n)):
        raise CheckpointError(f"checkpoint's sim/particle_index is not a permutation of {n} particles")
    if not np.array_equal(target, sim.particle_index):
        try:
            sim.reorder(np.argsort(sim.particle_index)[target])  # device index k takes model particle target[k]
        except ValueError as exc:
            raise CheckpointError(f"checkpoint's sim/particle_index does not fit this model: {exc}") from None
    saved_slots = int(config["wall_slots"])
    if saved_slots != sim.contacts.wall_slots:
        sizes = {"state/" + k: a.shape[0] for k, a in sim.state_arrays().items() if k.startswith("contact_wall_")}
        arrays = _restride_wall_slots(arrays, n, saved_slots, sim.contacts.wall_slots, sizes)
    for name in _SIM_DEVICE:
        if name in keep:
            continue
        saved = arrays["sim/" + name]
        _assign(getattr(sim, name), saved[target] if _per_particle(name, saved, n) else saved, "sim/" + name)
    pair_buffers = {"contact_" + k for k in PAIR_ARRAYS}
    for name, dst in sim.state_arrays().items():
        key = "state/" + name
        if key not in arrays and name in _STATE_SINCE:
            dst.fill_(_STATE_SINCE[name])
            continue
        if key not in arrays:
            raise CheckpointError(f"checkpoint has no state array {name!r}")
        _assign(dst, arrays[key], key, grows=name in pair_buffers)
    sim.health.apply_options()
    sim._write_thread_maps()
    sim.step_count = int(header["step_count"])
    sim._last_status = sim.status.numpy()
    sim._graphs.clear()
    sim._good = None
    sim.checkpoint_meta = dict(header.get("user", {}))
    sim.checkpoint_extra = {k[len("extra/"):]: v for k, v in arrays.items() if k.startswith("extra/")}
    sim._pending_state = {}
    for name, info in header.get("objects", {}).items():
        prefix = f"object/{name}/"
        obj_arrays = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
        if name in sim._registered:
            restore_object(name, sim._registered[name], obj_arrays, info.get("host"))
        else:
            sim._pending_state[name] = (obj_arrays, info.get("host"))


def load(path, *, device=None, **overrides):
    """Rebuild a :class:`Simulator` from a checkpoint (see :meth:`Simulator.load`)."""
    from .simulator import Simulator

    header, arrays = read(path)
    config = dict(header["config"])
    config["bounds"] = None if config["bounds"] is None else tuple(np.array(b) for b in config["bounds"])
    config["initial_overlap_limit"] = None  # the saved state continues a run; its start was checked
    config["world_strength"] = arrays["sim/world_strength"].astype(np.float64)  # unless overridden (below)
    config.setdefault("force_mode", "particle")  # checkpoints written before the option existed
    config.setdefault("force_block_dim", None)
    config.setdefault("force_max_registers", None)
    config.setdefault("search_max_registers", "auto")
    config.setdefault("fast_math", False)
    config.setdefault("reorder_interval", 0)
    config.setdefault("reorder_cell_size", None)
    saved_initial_limit = header["config"]["initial_overlap_limit"]
    valid = set(config) | {"failure_checkpoint"}
    unknown = set(overrides) - valid
    require(not unknown, "overrides", sorted(unknown), f"constructor options among {sorted(valid)}")
    config.update(overrides)
    with values_checked_already():  # warned about when the run was built
        model = _build_model(header, arrays, device)
        law = law_from_dict(header["law"])
    dt = config.pop("dt")
    gravity = config.pop("gravity")
    steps = _steps_at_new_dt(header, dt)  # before the build: a dt refused here neither builds nor warns
    sim = Simulator(model, law, dt, gravity, **config)
    if "initial_overlap_limit" not in overrides:
        sim.initial_overlap_limit = saved_initial_limit
    _apply(sim, header, arrays, keep=("world_strength",) if "world_strength" in overrides else ())
    if steps is not None:  # renumbered so that the simulated time stays the saved one
        sim.step_count = steps
        sim.step_counter.assign(np.array([steps], dtype=np.int32))
    return sim


def _steps_at_new_dt(header, dt):
    """The saved state's step count at a ``dt`` other than the saved one (None: the same dt, or one the Simulator
    refuses by itself); ``ValueError`` unless ``dt`` divides the saved time and no registered object counts steps."""
    saved_dt = float(header["config"]["dt"])
    if not (is_real(dt) and math.isfinite(dt) and dt > 0) or dt == saved_dt:
        return None
    t = int(header["step_count"]) * saved_dt
    steps = t / dt
    require(abs(steps - round(steps)) <= 1e-6, "dt", dt,
            f"a time step that divides the saved time t = {t:.9g} s (saved dt {saved_dt!r} s, e.g. dt = saved dt / 2)")
    require(not header.get("objects"), "dt", dt,
            f"the saved dt {saved_dt!r} s: the checkpoint holds the state of registered objects "
            f"({', '.join(sorted(header['objects']))}), which count in steps")
    return int(round(steps))


def load_state(sim, path):
    """Restore a checkpoint into an existing simulator of the same scene (see :meth:`Simulator.load_state`)."""
    header, arrays = read(path)
    model = sim.model
    problems = []
    if header["particle_count"] != model.particle_count:
        problems.append(f"{header['particle_count']} particles, this simulator has {model.particle_count}")
    if header["precision"] != model.precision:
        problems.append(f"precision {header['precision']}, this simulator's is {model.precision}")
    if len(header["walls"]) != model.wall_count:
        problems.append(f"{len(header['walls'])} walls, this simulator has {model.wall_count}")
    if header["law"] != json.loads(json.dumps(law_to_dict(sim.law))):
        problems.append(f"law {header['law']}, this simulator's is {law_to_dict(sim.law)}")
    if header.get("world_count", 1) != model.world_count:
        problems.append(f"{header.get('world_count', 1)} worlds, this simulator has {model.world_count}")
    if header["materials"] != json.loads(json.dumps([dataclasses.asdict(m) for m in model.materials])):
        problems.append(f"materials {header['materials']}, this simulator's are "
                        f"{[dataclasses.asdict(m) for m in model.materials]}")
    walls = [{k: w[k] for k in _WALL_IDENTITY} for w in header["walls"]]
    if len(walls) == model.wall_count and walls != [{k: _wall_to_dict(w)[k] for k in _WALL_IDENTITY}
                                                    for w in model.walls]:
        problems.append(f"walls {walls}, this simulator's differ in {'/'.join(_WALL_IDENTITY)}")
    if not math.isclose(header["config"]["dt"], sim.dt, rel_tol=0, abs_tol=0):
        problems.append(f"dt={header['config']['dt']!r} s, this simulator's is {sim.dt!r} s")
    if not problems:
        problems += [f"other {what}" for what, key in (("particle radii", "radius_host"),
                                                       ("particle materials", "material_host"),
                                                       ("particle worlds", "world_host"))
                     if not np.array_equal(arrays["model/" + key], getattr(model, key))]
    if problems:
        raise CheckpointError(f"checkpoint {os.fspath(path)!r} is of another scene: " + "; ".join(problems))
    _apply(sim, header, arrays)


class PeriodicCheckpoint:
    """A simulator monitor that saves a checkpoint every ``every`` steps.

    Append it to ``sim.monitors``. It runs at interval ends, so checkpoints fall on the first
    interval end at or after each multiple of ``every`` steps.

    Args:
        path: Checkpoint path; may contain ``{step}`` to keep one file per checkpoint.
        every: Steps between checkpoints, >= 1.
        meta: Optional callable ``meta(sim) -> dict`` (or a dict) stored as the checkpoint's meta.
        extra: Optional callable ``extra(sim) -> dict of arrays`` (or a dict).
        after_save: Callables ``f()`` run after each checkpoint (e.g. a USD writer's ``flush``, so that a
            killed run keeps its frames up to the checkpoint it resumes from).
    """

    def __init__(self, path, every, *, meta=None, extra=None, after_save=()):
        require(isinstance(path, (str, os.PathLike)), "path", path, "a file path")
        require(is_whole(every) and every >= 1, "every", every, "an integer >= 1 step")
        self.path = os.fspath(path)
        self.every = int(every)
        self.meta = meta
        self.extra = extra
        self.after_save = list(after_save)
        self.last_step = None
        self.last_path = None

    def __call__(self, sim):
        if self.last_step is None:
            self.last_step = sim.step_count - sim.step_count % self.every
        if sim.step_count - self.last_step < self.every:
            return
        meta = self.meta(sim) if callable(self.meta) else self.meta
        extra = self.extra(sim) if callable(self.extra) else self.extra
        path = self.path.format(step=sim.step_count) if "{step" in self.path else self.path
        self.last_path = sim.save(path, meta=meta, extra=extra)
        self.last_step = sim.step_count - sim.step_count % self.every
        for f in self.after_save:
            f()
