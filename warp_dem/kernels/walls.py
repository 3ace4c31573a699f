"""Distance from a sphere centre to a wall (infinite plane, rectangle or triangle mesh)."""

import functools

import warp as wp

from ..model import WALL_KINDS, WALL_MESH, WALL_PLANE, WALL_RECT, vec3_type


@functools.cache
def make_wall_geometry(scalar, kinds=WALL_KINDS):
    """Build ``wall_distance`` for ``scalar`` and the wall kinds a scene has (``kinds``, a sorted tuple; the
    others are compiled out: without mesh walls no mesh query and its stack, in the force kernels' registers).

    ``wall_distance(kind, mesh, point, normal, edge_u, edge_v, offset, x, max_dist)`` returns
    (distance from x to the wall [m], unit vector from x towards the wall, found). Walls move by
    rigid translation ``offset`` [m]; meshes are queried at ``x - offset`` so they never refit.
    A plane is one-sided: the distance is signed, negative behind the plane. A rectangle (corner
    ``point``, perpendicular edges ``edge_u``, ``edge_v`` [m], unit ``normal``) and a mesh are
    two-sided and found only within ``max_dist`` [m].
    """
    vec3 = vec3_type(scalar)
    bary_eps = scalar(1.0e-6)  # barycentric margin: closer to an edge, use the edge/vertex closest point

    @wp.func
    def rect_distance(p: vec3, point: vec3, normal: vec3, edge_u: vec3, edge_v: vec3, max_dist: scalar):
        r = p - point
        # Closed form, in the working precision: no mesh query (a BVH walk of dependent loads, the
        # longest chain of a wall contact) and no float32 round trip.
        a = wp.dot(r, edge_u) / wp.dot(edge_u, edge_u)
        b = wp.dot(r, edge_v) / wp.dot(edge_v, edge_v)
        signed = wp.dot(r, normal)
        if a > scalar(0.0) and a < scalar(1.0) and b > scalar(0.0) and b < scalar(1.0):
            if wp.abs(signed) > max_dist:
                return scalar(0.0), vec3(scalar(0.0), scalar(0.0), scalar(1.0)), False
            if signed >= scalar(0.0):
                return signed, -normal, True
            return -signed, normal, True
        # Beyond an edge: the closest point is on the rim (the edges are perpendicular).
        closest = point + wp.clamp(a, scalar(0.0), scalar(1.0)) * edge_u + wp.clamp(b, scalar(0.0),
                                                                                       scalar(1.0)) * edge_v
        away = p - closest
        dist = wp.length(away)
        if dist > max_dist:
            return scalar(0.0), vec3(scalar(0.0), scalar(0.0), scalar(1.0)), False
        if dist > scalar(1.0e-12):
            return dist, -away / dist, True
        if signed >= scalar(0.0):
            return scalar(0.0), -normal, True
        return scalar(0.0), normal, True

    @wp.func
    def mesh_distance(mesh: wp.uint64, p: vec3, max_dist: scalar):
        pf = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
        q = wp.mesh_query_point_no_sign(mesh, pf, wp.float32(max_dist))
        if not q.result:
            return scalar(0.0), vec3(scalar(0.0), scalar(0.0), scalar(1.0)), False
        w_bary = scalar(1.0) - scalar(q.u) - scalar(q.v)
        if scalar(q.u) > bary_eps and scalar(q.v) > bary_eps and w_bary > bary_eps:
            # Closest point inside the face: project onto the face plane. The barycentric point
            # from mesh_eval_position carries a float32 error of ~1e-7 of the triangle size
            # laterally, which tilts the contact normal (a flat mesh would differ from a plane).
            fn = wp.mesh_eval_face_normal(mesh, q.face)
            p0 = wp.mesh_get_point(mesh, q.face * 3)
            normal = vec3(scalar(fn[0]), scalar(fn[1]), scalar(fn[2]))
            signed = wp.dot(p - vec3(scalar(p0[0]), scalar(p0[1]), scalar(p0[2])), normal)
            if signed >= scalar(0.0):
                return signed, -normal, True
            return -signed, normal, True
        cp = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        closest = vec3(scalar(cp[0]), scalar(cp[1]), scalar(cp[2]))
        away = p - closest
        dist = wp.length(away)
        if dist > scalar(1.0e-12):
            return dist, -away / dist, True
        fn = wp.mesh_eval_face_normal(mesh, q.face)
        return scalar(0.0), -vec3(scalar(fn[0]), scalar(fn[1]), scalar(fn[2])), True

    @wp.func
    def wall_distance(kind: wp.int32, mesh: wp.uint64, point: vec3, normal: vec3, edge_u: vec3, edge_v: vec3,
                      offset: vec3, x: vec3, max_dist: scalar):
        p = x - offset
        if wp.static(WALL_PLANE in kinds):
            if kind == WALL_PLANE:
                return wp.dot(p - point, normal), -normal, True
        if wp.static(WALL_RECT in kinds):
            if kind == WALL_RECT:
                return rect_distance(p, point, normal, edge_u, edge_v, max_dist)
        if wp.static(WALL_MESH in kinds):
            return mesh_distance(mesh, p, max_dist)
        return scalar(0.0), vec3(scalar(0.0), scalar(0.0), scalar(1.0)), False

    return wall_distance
