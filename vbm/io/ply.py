"""Binary PLY point clouds with colours and per-point attributes (map.ply), and mesh reading.

Layout written: ``x y z`` as ``double`` (float64, so a map reads back bit-identical; pass
``xyz_dtype=np.float32`` for ``float``), ``red green blue`` as ``uchar``, then one scalar
property per attribute in the array's own type (float64 → double, float32 → float, integers →
int, bool → uchar). The file is written by numpy in one ``tofile`` of a structured array —
Open3D's writer refuses empty clouds, and an empty map is a valid result — and reads in
Open3D, MeshLab, CloudCompare and COLMAP.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from vbm.errors import InputError
from vbm.io.atomic import atomic_write

# PLY scalar type names <-> numpy (little-endian chosen at write time)
_PLY_TO_NP = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_NP_TO_PLY = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}
_RESERVED = {"x", "y", "z", "red", "green", "blue"}


def _attr_dtype(name: str, a: np.ndarray) -> np.dtype:
    if a.dtype == bool:
        return np.dtype("u1")
    if np.issubdtype(a.dtype, np.integer):
        if a.dtype.itemsize <= 4:
            return np.dtype(a.dtype.str[1:])
        lo, hi = (int(a.min()), int(a.max())) if a.size else (0, 0)
        if lo < -2**31 or hi >= 2**31:
            raise ValueError(f"attribute '{name}' has values outside int32, which PLY cannot store")
        return np.dtype("i4")
    if a.dtype == np.float32:
        return np.dtype("f4")
    if np.issubdtype(a.dtype, np.floating):
        return np.dtype("f8")
    raise ValueError(f"attribute '{name}' has dtype {a.dtype}; PLY stores numbers only")


def write_point_cloud(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None,
                      attributes: Mapping[str, np.ndarray] | None = None,
                      xyz_dtype: Any = np.float64, comment: str | None = None) -> Path:
    """Write points [N,3], optional uint8 colours [N,3] and per-point scalar attributes as binary PLY, atomically."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be [N,3], got shape {xyz.shape}")
    n = len(xyz)
    fields: list[tuple[str, np.dtype]] = [(c, np.dtype(xyz_dtype).newbyteorder("<")) for c in "xyz"]
    if fields[0][1].kind != "f":
        raise ValueError(f"xyz_dtype must be float32 or float64, got {xyz_dtype}")
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"rgb must be [N,3] = [{n},3], got {rgb.shape}")
        if rgb.dtype != np.uint8:
            if np.issubdtype(rgb.dtype, np.floating):
                raise ValueError("rgb must be uint8 (0-255); convert float colours with (c * 255).round()")
            if rgb.size and (rgb.min() < 0 or rgb.max() > 255):
                raise ValueError("rgb values must be in 0..255")
        fields += [(c, np.dtype("u1")) for c in ("red", "green", "blue")]
    attrs: dict[str, np.ndarray] = {}
    for name, values in (attributes or {}).items():
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or name in _RESERVED:
            raise ValueError(f"attribute name {name!r} is not a free PLY property name")
        a = np.asarray(values)
        if a.shape not in ((n,), (n, 1)):
            raise ValueError(f"attribute '{name}' must have shape [{n}], got {a.shape}")
        attrs[name] = a.reshape(n)
        fields.append((name, _attr_dtype(name, attrs[name]).newbyteorder("<")))
    rec = np.empty(n, dtype=np.dtype(fields))
    for i, c in enumerate("xyz"):
        rec[c] = xyz[:, i]
    if rgb is not None:
        for i, c in enumerate(("red", "green", "blue")):
            rec[c] = rgb[:, i]
    for name, a in attrs.items():
        rec[name] = a
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header += [f"comment {line}" for line in comment.splitlines()]
    header.append(f"element vertex {n}")
    header += [f"property {_NP_TO_PLY[dt.str[1:]]} {name}" for name, dt in fields]
    header.append("end_header")
    with atomic_write(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())
    return Path(path)


def _parse_header(path: Path, f, keep_lists: bool = False
                  ) -> tuple[str, list[tuple[str, int, list[tuple[str, str]] | None]]]:
    """(format, [(element name, count, [(property, type)] or None if it has list properties)]).

    With ``keep_lists`` a list property is kept as ``(name, "list count_type item_type")``.
    """
    magic = f.readline()
    if magic.strip() != b"ply":
        raise InputError("not a PLY file (first line is not 'ply')", path=path)
    fmt = None
    elements: list[list[Any]] = []
    while True:
        line = f.readline()
        if not line:
            raise InputError("PLY header has no 'end_header'", path=path)
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
        elif words[0] == "element" and len(words) == 3:
            try:
                elements.append([words[1], int(words[2]), []])
            except ValueError:
                raise InputError(f"bad PLY element line {line.strip()!r}", path=path) from None
            if elements[-1][1] < 0:
                raise InputError(f"negative PLY element count {line.strip()!r}", path=path)
        elif words[0] == "property" and elements:
            if len(words) >= 2 and words[1] == "list":
                if keep_lists and elements[-1][2] is not None and len(words) == 5 \
                        and words[2] in _PLY_TO_NP and words[3] in _PLY_TO_NP:
                    elements[-1][2].append((words[4], f"list {words[2]} {words[3]}"))
                else:
                    elements[-1][2] = None
            elif len(words) == 3 and elements[-1][2] is not None:
                if words[1] not in _PLY_TO_NP:
                    raise InputError(f"unknown PLY property type '{words[1]}'", path=path)
                if any(words[2] == name for name, _ in elements[-1][2]):
                    raise InputError(f"PLY element '{elements[-1][0]}' has property '{words[2]}' twice",
                                     path=path)
                elements[-1][2].append((words[2], words[1]))
        else:
            raise InputError(f"bad PLY header line {line.strip()!r}", path=path)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unknown PLY format {fmt!r}", path=path)
    return fmt, [tuple(e) for e in elements]


def read_point_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """(xyz[N,3] float64, rgb[N,3] uint8 or None, {attribute: array[N]}) from a PLY file's vertex element.

    Reads ascii and binary PLY whose vertex element comes first (every common writer's
    layout). Float colours in [0, 1] are scaled to uint8; normals come back as attributes
    ``nx``, ``ny``, ``nz``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "expected a PLY file, found a folder",
                         path=path)
    with open(path, "rb") as f:
        fmt, elements = _parse_header(path, f)
        if not elements or elements[0][0] != "vertex":
            raise InputError("PLY file has no 'vertex' element first", path=path)
        _, n, props = elements[0]
        if props is None:
            raise InputError("PLY vertex element has list properties, which vbm does not read", path=path)
        names = [p for p, _ in props]
        for c in "xyz":
            if c not in names:
                raise InputError("PLY vertex element has no coordinate", path=path, field=c)
        order = ">" if fmt == "binary_big_endian" else "<"
        dt = np.dtype([(p, order + _PLY_TO_NP[t]) for p, t in props])
        if fmt == "ascii":
            rows = [f.readline().decode("ascii", errors="replace") for _ in range(n)]
            try:
                table = np.loadtxt(rows, ndmin=2) if n else np.zeros((0, len(props)))
            except ValueError as err:
                raise InputError(f"bad ascii PLY vertex data ({err})", path=path) from None
            if table.shape != (n, len(props)):
                raise InputError(f"expected {n} vertex rows of {len(props)} numbers", path=path)
            rec = np.empty(n, dtype=dt)
            for i, p in enumerate(names):
                rec[p] = table[:, i]
        else:
            data = f.read(n * dt.itemsize)
            if len(data) < n * dt.itemsize:
                raise InputError(f"PLY file is truncated: header says {n} vertices, "
                                 f"data holds {len(data) // max(dt.itemsize, 1)}", path=path)
            rec = np.frombuffer(data, dtype=dt, count=n)
    xyz = np.column_stack([rec[c].astype(np.float64) for c in "xyz"]) if n else np.zeros((0, 3))
    rgb = None
    colour_names = [c for c in ("red", "green", "blue") if c in names]
    if len(colour_names) == 3:
        cols = np.column_stack([rec[c] for c in colour_names]) if n else np.zeros((0, 3))
        if np.issubdtype(cols.dtype, np.floating):
            cols = np.round(np.clip(cols, 0.0, 1.0) * 255.0)
        rgb = np.clip(cols, 0, 255).astype(np.uint8).reshape(n, 3)
    attributes = {p: rec[p].astype(rec[p].dtype.newbyteorder("=")).copy()
                  for p in names if p not in _RESERVED}
    return xyz, rgb, attributes


def _read_ply_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices[N,3] float64, triangles[M,3] int32) of a PLY mesh, read and checked here.

    Open3D's PLY reader crashes the process (segmentation fault) on some malformed files, so
    PLY meshes are parsed by vbm: a ``vertex`` element of scalar properties first, then an
    optional ``face`` element whose list property ``vertex_indices`` (or ``vertex_index``)
    holds polygons; polygons of more than 3 corners are split into fans.
    """
    with open(path, "rb") as f:
        fmt, elements = _parse_header(path, f, keep_lists=True)
        if not elements or elements[0][0] != "vertex" or elements[0][2] is None:
            raise InputError("PLY mesh has no 'vertex' element of scalar properties first", path=path)
        _, n, vprops = elements[0]
        if any(t.startswith("list") for _, t in vprops):
            raise InputError("PLY vertex element has list properties, which vbm does not read", path=path)
        names = [p for p, _ in vprops]
        if any(c not in names for c in "xyz"):
            raise InputError("PLY vertex element lacks x, y or z", path=path)
        order = ">" if fmt == "binary_big_endian" else "<"
        faces_el = elements[1] if len(elements) > 1 and elements[1][0] == "face" else None
        if faces_el is not None and faces_el[2] is None:
            raise InputError("PLY face element has a property vbm cannot read", path=path)
        if fmt == "ascii":
            lines = f.read().decode("ascii", errors="replace").splitlines()
            lines = [ln for ln in lines if ln.strip()]
            if len(lines) < n:
                raise InputError(f"PLY file is truncated: its header promises {n} vertices", path=path)
            try:
                table = np.loadtxt(lines[:n], ndmin=2) if n else np.zeros((0, len(vprops)))
            except ValueError as err:
                raise InputError(f"bad ascii PLY vertex data ({err})", path=path) from None
            if table.shape != (n, len(vprops)):
                raise InputError(f"expected {n} vertex rows of {len(vprops)} numbers", path=path)
            xyz = table[:, [names.index(c) for c in "xyz"]]
            polygons = _ascii_polygons(path, lines[n:], faces_el)
        else:
            dt = np.dtype([(p, order + _PLY_TO_NP[t]) for p, t in vprops])
            data = f.read(n * dt.itemsize)
            if len(data) < n * dt.itemsize:
                raise InputError(f"PLY file is truncated: header says {n} vertices", path=path)
            rec = np.frombuffer(data, dtype=dt, count=n)
            xyz = np.column_stack([rec[c].astype(np.float64) for c in "xyz"]) if n else np.zeros((0, 3))
            polygons = _binary_polygons(path, f, faces_el, order)
    triangles = [[p[0], p[k], p[k + 1]] for p in polygons for k in range(1, len(p) - 1)]
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if tri.size and (tri.min() < 0 or tri.max() >= n):
        raise InputError(f"a face names a vertex beyond the {n} vertices", path=path)
    if not np.all(np.isfinite(xyz)):
        raise InputError("PLY vertices hold non-finite coordinates", path=path)
    return xyz.astype(np.float64), tri.astype(np.int32)


def _face_layout(path: Path, faces_el) -> tuple[int, list[tuple[str, str]]]:
    props = faces_el[2]
    idx = [i for i, (p, t) in enumerate(props) if t.startswith("list") and p in ("vertex_indices", "vertex_index")]
    if not idx:
        raise InputError("PLY face element has no 'vertex_indices' list", path=path)
    return idx[0], props


def _ascii_polygons(path: Path, lines: list[str], faces_el) -> list[list[int]]:
    if faces_el is None:
        return []
    which, props = _face_layout(path, faces_el)
    n_faces = faces_el[1]
    if len(lines) < n_faces:
        raise InputError(f"PLY file is truncated: its header promises {n_faces} faces", path=path)
    polygons = []
    for k in range(n_faces):
        words = lines[k].split()
        pos, poly = 0, None
        try:
            for i, (_, t) in enumerate(props):
                if t.startswith("list"):
                    count = int(words[pos])
                    if count < 0 or pos + 1 + count > len(words):
                        raise ValueError
                    items = [int(float(w)) for w in words[pos + 1:pos + 1 + count]]
                    pos += 1 + count
                    if i == which:
                        poly = items
                else:
                    float(words[pos])
                    pos += 1
        except (ValueError, IndexError):
            raise InputError(f"face {k}: not a list of vertex indices", path=path) from None
        if poly is None or len(poly) < 3:
            raise InputError(f"face {k} has fewer than 3 corners", path=path)
        polygons.append(poly)
    return polygons


def _binary_polygons(path: Path, f, faces_el, order: str) -> list[list[int]] | np.ndarray:
    if faces_el is None:
        return []
    which, props = _face_layout(path, faces_el)
    n_faces = faces_el[1]
    body = f.read()
    # fast path: the usual single "list uchar int vertex_indices" of triangles is a fixed record
    if len(props) == 1:
        _, ctype, itype = props[0][1].split()
        rec = np.dtype([("n", order + _PLY_TO_NP[ctype]), ("i", order + _PLY_TO_NP[itype], 3)])
        if len(body) >= n_faces * rec.itemsize:
            tri = np.frombuffer(body, rec, n_faces)
            if np.all(tri["n"] == 3):
                return tri["i"].astype(np.int64)
    polygons, pos = [], 0
    for k in range(n_faces):
        poly = None
        for i, (_, t) in enumerate(props):
            try:
                if t.startswith("list"):
                    _, ctype, itype = t.split()
                    cdt, idt = np.dtype(order + _PLY_TO_NP[ctype]), np.dtype(order + _PLY_TO_NP[itype])
                    count = int(np.frombuffer(body, cdt, 1, pos)[0])
                    pos += cdt.itemsize
                    if count < 0 or pos + count * idt.itemsize > len(body):
                        raise ValueError
                    items = np.frombuffer(body, idt, count, pos).astype(np.int64).tolist()
                    pos += count * idt.itemsize
                    if i == which:
                        poly = items
                else:
                    pos += np.dtype(_PLY_TO_NP[t]).itemsize
                    if pos > len(body):
                        raise ValueError
            except ValueError:
                raise InputError(f"PLY file is truncated or malformed at face {k}", path=path) from None
        if poly is None or len(poly) < 3:
            raise InputError(f"face {k} has fewer than 3 corners", path=path)
        polygons.append(poly)
    return polygons


def read_triangle_mesh(path: str | Path):
    """An ``open3d.geometry.TriangleMesh`` from a PLY/OBJ/STL/OFF/GLB file; InputError when empty or unreadable.

    PLY is parsed by vbm (see ``_read_ply_mesh``); other formats go to Open3D's readers.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "expected a mesh file, found a folder",
                         path=path)
    if path.suffix.lower() == ".ply":
        with open(path, "rb") as f:
            is_ply = f.readline().strip() == b"ply"
        if not is_ply:
            raise InputError("no mesh could be read (not a PLY file: its first line is not 'ply')", path=path)
        xyz, tri = _read_ply_mesh(path)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(xyz), o3d.utility.Vector3iVector(tri))
    else:
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.vertices) == 0:
        raise InputError("no mesh could be read (unsupported format or no vertices)", path=path)
    return mesh
