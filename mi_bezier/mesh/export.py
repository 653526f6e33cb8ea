"""Writing a :class:`~mi_bezier.mesh.tessellation.Tessellation` as a PLY or OBJ triangle mesh.

Both writers are vectorized with numpy (no Python loop over vertices or faces) and keep every
vertex attribute of the tessellation: position, unit normal and the patch's own ``(u, v)``.

- PLY: binary little endian, ``element vertex`` with ``float x y z nx ny nz u v`` and
  ``element face`` with ``property list uchar uint vertex_indices``: the layout Mitsuba's ``ply``
  plugin reads natively (it keeps ``(u, v)`` as they are, so a loaded PLY carries the same
  ``si.uv`` as the ``bezier`` shape).
- OBJ: ``v``, ``vn``, ``vt`` lines and ``f a/a/a b/b/b c/c/c`` faces (1-based, one index per
  vertex for all three attributes). OBJ's ``vt`` axis points up while Mitsuba's ``uv`` (and the
  ``bezier`` shape's) follows image rows: Mitsuba's ``obj`` plugin, like other OBJ readers,
  reads ``vt s t`` as ``uv = (s, 1 - t)``. So ``vt`` stores ``(u, 1 - v)``, and a loaded OBJ
  carries the same ``si.uv`` (and texture mapping) as the ``bezier`` shape too.
"""

from __future__ import annotations

import os

import numpy as np

#: Rows formatted per ``%`` operation when writing OBJ text (bounds the temporary memory).
_OBJ_CHUNK = 1 << 16

_PLY_VERTEX = np.dtype([(name, "<f4") for name in ("x", "y", "z", "nx", "ny", "nz", "u", "v")])
_PLY_FACE = np.dtype([("count", "u1"), ("indices", "<u4", (3,))])  # packed: 13 bytes


def write_mesh(filename, mesh, comment: str | None = None) -> None:
    """Write ``mesh`` as PLY or OBJ, chosen by the extension of ``filename``.

    Args:
        filename: a path ending in ``.ply`` or ``.obj`` (case-insensitive).
        mesh: a :class:`~mi_bezier.mesh.tessellation.Tessellation`.
        comment: optional one-line comment stored in the file's header.

    Raises:
        ValueError: for another extension.
    """
    extension = os.path.splitext(os.fspath(filename))[1].lower()
    writers = {".ply": write_ply, ".obj": write_obj}
    if extension not in writers:
        raise ValueError(f"{os.fspath(filename)}: unknown mesh format '{extension}' "
                         "(use .ply or .obj)")
    writers[extension](filename, mesh, comment)


def write_ply(filename, mesh, comment: str | None = None) -> None:
    """Write ``mesh`` as a binary little-endian PLY file (see the module docstring).

    Args:
        filename: path of the file to write.
        mesh: a :class:`~mi_bezier.mesh.tessellation.Tessellation`.
        comment: optional one-line comment stored in the header.
    """
    positions, normals, texcoords, faces = _arrays(mesh)
    vertices = np.empty(positions.shape[0], dtype=_PLY_VERTEX)
    for k, name in enumerate(("x", "y", "z")):
        vertices[name] = positions[:, k]
        vertices["n" + name] = normals[:, k]
    vertices["u"], vertices["v"] = texcoords[:, 0], texcoords[:, 1]
    records = np.empty(faces.shape[0], dtype=_PLY_FACE)
    records["count"] = 3
    records["indices"] = faces

    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {line}" for line in _comment_lines(comment)]
    header += [f"element vertex {vertices.shape[0]}"]
    header += [f"property float {name}" for name in _PLY_VERTEX.names]
    header += [f"element face {records.shape[0]}",
               "property list uchar uint vertex_indices", "end_header"]
    with open(os.fspath(filename), "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertices.tobytes())
        f.write(records.tobytes())


def write_obj(filename, mesh, comment: str | None = None) -> None:
    """Write ``mesh`` as a Wavefront OBJ file (see the module docstring).

    Coordinates are written with 9 significant digits, so the float32 values read back exactly.

    Args:
        filename: path of the file to write.
        mesh: a :class:`~mi_bezier.mesh.tessellation.Tessellation`.
        comment: optional one-line comment stored at the top of the file.
    """
    positions, normals, texcoords, faces = _arrays(mesh)
    corners = np.repeat(faces.astype(np.int64) + 1, 3, axis=1)  # a/a/a: same index thrice
    with open(os.fspath(filename), "w", encoding="ascii", newline="\n") as f:
        for line in _comment_lines(comment):
            f.write(f"# {line}\n")
        f.write(f"# {positions.shape[0]} vertices, {faces.shape[0]} triangles\n")
        _write_rows(f, "v %.9g %.9g %.9g\n", positions)
        _write_rows(f, "vn %.9g %.9g %.9g\n", normals)
        flipped = np.stack([texcoords[:, 0], 1.0 - texcoords[:, 1]], axis=1)
        _write_rows(f, "vt %.9g %.9g\n", flipped)
        _write_rows(f, "f %d/%d/%d %d/%d/%d %d/%d/%d\n", corners)


def _arrays(mesh):
    """The tessellation's arrays with the dtypes and shapes the writers rely on, checked."""
    positions = np.asarray(mesh.positions, dtype=np.float32).reshape(-1, 3)
    normals = np.asarray(mesh.normals, dtype=np.float32).reshape(-1, 3)
    texcoords = np.asarray(mesh.texcoords, dtype=np.float32).reshape(-1, 2)
    faces = np.asarray(mesh.faces).reshape(-1, 3)
    count = positions.shape[0]
    if normals.shape[0] != count or texcoords.shape[0] != count:
        raise ValueError(f"mesh attributes disagree: {count} positions, {normals.shape[0]} "
                         f"normals, {texcoords.shape[0]} texcoords")
    if faces.size and (faces.min() < 0 or faces.max() >= count):
        raise ValueError(f"mesh faces index outside the {count} vertices")
    return positions, normals, texcoords, faces.astype(np.uint32)


def _write_rows(f, row_format: str, array) -> None:
    """Write every row of a 2D array with one ``%`` format per chunk of rows (no row loop)."""
    for start in range(0, array.shape[0], _OBJ_CHUNK):
        chunk = array[start:start + _OBJ_CHUNK]
        f.write((row_format * chunk.shape[0]) % tuple(chunk.ravel().tolist()))


def _comment_lines(comment):
    return [] if not comment else [line.strip() for line in str(comment).splitlines()
                                   if line.strip()]


__all__ = ["write_mesh", "write_obj", "write_ply"]
