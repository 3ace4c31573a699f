"""Distance from a sphere centre to a wall (infinite plane or triangle mesh)."""

import functools

import warp as wp

from ..model import WALL_PLANE, vec3_type


@functools.cache
def make_wall_geometry(scalar):
    """Build ``wall_distance`` for ``scalar``.

    ``wall_distance(kind, mesh, point, normal, offset, x, max_dist)`` returns
    (distance from x to the wall [m], unit vector from x towards the wall, found). Walls move by
    rigid translation ``offset`` [m]; meshes are queried at ``x - offset`` so they never refit.
    A plane is one-sided: the distance is signed, negative behind the plane.
    """
    vec3 = vec3_type(scalar)

    @wp.func
    def wall_distance(kind: wp.int32, mesh: wp.uint64, point: vec3, normal: vec3, offset: vec3, x: vec3,
                      max_dist: scalar):
        p = x - offset
        if kind == WALL_PLANE:
            return wp.dot(p - point, normal), -normal, True
        pf = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
        q = wp.mesh_query_point_no_sign(mesh, pf, wp.float32(max_dist))
        if not q.result:
            return scalar(0.0), vec3(scalar(0.0), scalar(0.0), scalar(1.0)), False
        cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        closest = vec3(scalar(cp[0]), scalar(cp[1]), scalar(cp[2]))
        away = p - closest
        dist = wp.length(away)
        if dist > scalar(1.0e-12):
            return dist, -away / dist, True
        fn = wp.mesh_eval_face_normal(mesh, q.face)
        return scalar(0.0), -vec3(scalar(fn[0]), scalar(fn[1]), scalar(fn[2])), True

    return wall_distance
