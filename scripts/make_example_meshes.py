#!/usr/bin/env python3
"""Writes the example objects of examples/objects/ (standard library only; deterministic):

- mug.obj      (OBJ, mm): a cup with a closed base, an open top and a wall 4 mm thick, and a handle
               (half a torus) on its side; no symmetry: its axis runs from base to rim;
- bracket.stl  (STL, binary, mm): an L-shaped angle bracket, legs 120 and 60 mm, 30 wide, 6 thick;
               no symmetry: its axis runs from the bend along the long leg;
- tee.ply      (PLY, ASCII, mm): a pipe tee, a 110 mm run of radius 16 and a 45 mm branch of
               radius 13; flip-symmetric along the run.

    python3 scripts/make_example_meshes.py [OUT_DIR]     (default examples/objects)

The spec that uses them is examples/objects/objects.toml (committed beside them).
"""
import math
import os
import struct
import sys


def revolve(profile, segments):
    """A surface of revolution about z: `profile` is a list of (r, z) points, each ring of
    `segments` vertices; consecutive rings joined by quads (two triangles, outward for a profile
    that runs counter-clockwise in the (r, z) half-plane seen with r to the right)."""
    vertices, triangles = [], []
    for r, z in profile:
        for k in range(segments):
            a = 2 * math.pi * k / segments
            vertices.append((r * math.cos(a), r * math.sin(a), z))
    for i in range(len(profile) - 1):
        for k in range(segments):
            a, b = i * segments + k, i * segments + (k + 1) % segments
            c, d = a + segments, b + segments
            triangles += [(a, b, d), (a, d, c)]
    return vertices, triangles


def cap(vertices, triangles, ring_start, segments, z, up):
    """Closes a ring of `segments` vertices with a fan around a new centre vertex at height z."""
    centre = len(vertices)
    vertices.append((0.0, 0.0, z))
    for k in range(segments):
        a, b = ring_start + k, ring_start + (k + 1) % segments
        triangles.append((centre, a, b) if up else (centre, b, a))


def merge(parts):
    vertices, triangles = [], []
    for v, t in parts:
        offset = len(vertices)
        vertices += v
        triangles += [(a + offset, b + offset, c + offset) for a, b, c in t]
    return vertices, triangles


def transform(mesh, f):
    v, t = mesh
    return [f(p) for p in v], t


def mug():
    seg = 48
    r_out, r_in, height, base = 40.0, 36.0, 95.0, 6.0
    # Outer wall up, rim across, inner wall down to the inner floor.
    profile = [(r_out, 0.0), (r_out, height), (r_in, height), (r_in, base)]
    v, t = revolve(profile, seg)
    cap(v, t, 0, seg, 0.0, up=False)  # the base, facing down
    cap(v, t, 3 * seg, seg, base, up=True)  # the inner floor, facing up
    # The handle: a tube of radius 6 along half a circle of radius 26 in the xz-plane, centred on
    # the wall at mid-height, its ends inside the wall, each closed by a fan.
    ring, tube_seg, steps = 26.0, 12, 16
    cx, cz = r_out - 2.0, 0.5 * height
    hv, ht = [], []
    for i in range(steps + 1):
        phi = -math.pi / 2 + math.pi * i / steps
        centre = (cx + ring * math.cos(phi), 0.0, cz + ring * math.sin(phi))
        normal = (math.cos(phi), 0.0, math.sin(phi))
        for k in range(tube_seg):
            a = 2 * math.pi * k / tube_seg
            d = (normal[0] * math.cos(a), math.sin(a), normal[2] * math.cos(a))
            hv.append(tuple(centre[j] + 6.0 * d[j] for j in range(3)))
    for i in range(steps):
        for k in range(tube_seg):
            a, b = i * tube_seg + k, i * tube_seg + (k + 1) % tube_seg
            c, d = a + tube_seg, b + tube_seg
            ht += [(a, d, b), (a, c, d)]
    for end, flip in ((0, True), (steps, False)):
        phi = -math.pi / 2 + math.pi * end / steps
        centre = len(hv)
        hv.append((cx + ring * math.cos(phi), 0.0, cz + ring * math.sin(phi)))
        for k in range(tube_seg):
            a, b = end * tube_seg + k, end * tube_seg + (k + 1) % tube_seg
            ht.append((centre, b, a) if flip else (centre, a, b))
    return merge([(v, t), (hv, ht)])


def box(x0, x1, y0, y1, z0, z1):
    v = [(x, y, z) for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)]
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    t = []
    for a, b, c, d in quads:
        t += [(a, b, c), (a, c, d)]
    return v, t


def bracket():
    # Long leg along +x from the bend, short leg up along +z at x = 0.
    return merge([box(0.0, 120.0, 0.0, 30.0, 0.0, 6.0), box(0.0, 6.0, 0.0, 30.0, 6.0, 60.0)])


def cylinder(radius, z0, z1, seg):
    v, t = revolve([(radius, z0), (radius, z1)], seg)
    cap(v, t, 0, seg, z0, up=False)
    cap(v, t, seg, seg, z1, up=True)
    return v, t


def tee():
    seg = 32
    run = transform(cylinder(16.0, -55.0, 55.0, seg), lambda p: (p[2], p[1], p[0]))  # along x
    branch = transform(cylinder(13.0, 0.0, 45.0, seg), lambda p: (p[0], p[2], p[1]))  # along +y
    return merge([run, branch])


def write_obj(path, mesh):
    v, t = mesh
    with open(path, "w") as f:
        f.write("# detr-pose example: a mug (mm)\n")
        for p in v:
            f.write("v %.4f %.4f %.4f\n" % p)
        for a, b, c in t:
            f.write("f %d %d %d\n" % (a + 1, b + 1, c + 1))


def write_stl(path, mesh):
    v, t = mesh
    with open(path, "wb") as f:
        f.write(b"detr-pose example: an angle bracket (mm)".ljust(80, b" "))
        f.write(struct.pack("<I", len(t)))
        for tri in t:
            a, b, c = (v[i] for i in tri)
            u = [b[j] - a[j] for j in range(3)]
            w = [c[j] - a[j] for j in range(3)]
            n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]]
            norm = math.sqrt(sum(x * x for x in n)) or 1.0
            f.write(struct.pack("<3f", *(x / norm for x in n)))
            for p in (a, b, c):
                f.write(struct.pack("<3f", *p))
            f.write(struct.pack("<H", 0))


def write_ply(path, mesh):
    v, t = mesh
    with open(path, "w") as f:
        f.write("ply\nformat ascii 1.0\ncomment detr-pose example: a pipe tee (mm)\n")
        f.write("element vertex %d\nproperty float x\nproperty float y\nproperty float z\n" % len(v))
        f.write("element face %d\nproperty list uchar int vertex_indices\nend_header\n" % len(t))
        for p in v:
            f.write("%.4f %.4f %.4f\n" % p)
        for a, b, c in t:
            f.write("3 %d %d %d\n" % (a, b, c))


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "..", "examples", "objects")
    os.makedirs(out, exist_ok=True)
    write_obj(os.path.join(out, "mug.obj"), mug())
    write_stl(os.path.join(out, "bracket.stl"), bracket())
    write_ply(os.path.join(out, "tee.ply"), tee())
    print(out)


if __name__ == "__main__":
    main()
