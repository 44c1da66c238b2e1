"""Scene geometry: textured triangle meshes (height fields, quads, boxes, spheres, cylinders).

Every part carries per-vertex texture coordinates and normals and one material (a
``Texture``). Texture coordinates are in texture units (uv ∈ [0, 1] spans the texture;
outside it the texture repeats when ``wrap``), so the texel density on the surface is the
texture's ``texel_m`` everywhere. ``Scene.build()`` packs everything for the renderer.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vbm.simulate.textures import SRGB_LUT, Texture


@dataclass
class Part:
    """One mesh piece: vertices [n,3] (world, m), faces [m,3], uv [n,2], unit normals [n,3], a material id."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    normals: np.ndarray
    material: int
    name: str = ""


@dataclass
class PackedScene:
    """Everything the renderer needs, as flat contiguous arrays (see ``render.py``)."""

    vertices: np.ndarray      # [n,3] float32
    faces: np.ndarray         # [m,3] uint32
    uv: np.ndarray            # [n,2] float32
    normals: np.ndarray       # [n,3] float32
    face_material: np.ndarray  # [m] int32
    tex_data: np.ndarray      # all mip levels of all textures, uint8 RGB, flat
    tex_offset: np.ndarray    # [n_mat, max_levels] int64 start of each level in tex_data
    tex_w: np.ndarray         # [n_mat, max_levels] int32
    tex_h: np.ndarray         # [n_mat, max_levels] int32
    tex_levels: np.ndarray    # [n_mat] int32
    mat_texel: np.ndarray     # [n_mat] float32, level-0 texel side, m
    mat_wrap: np.ndarray      # [n_mat] uint8
    lut: np.ndarray           # [256] float32 sRGB -> linear


@dataclass
class Scene:
    """A list of parts and their textures; ``build()`` packs them, ``raycasting_scene()`` makes the BVH."""

    parts: list[Part] = field(default_factory=list)
    textures: list[Texture] = field(default_factory=list)

    def add_texture(self, tex: Texture) -> int:
        self.textures.append(tex)
        return len(self.textures) - 1

    def add(self, part: Part) -> Part:
        if not 0 <= part.material < len(self.textures):
            raise ValueError(f"part {part.name!r} uses material {part.material}, but only "
                             f"{len(self.textures)} textures exist")
        self.parts.append(part)
        return part

    @property
    def n_triangles(self) -> int:
        return int(sum(len(p.faces) for p in self.parts))

    def mesh_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Concatenated (vertices, faces, uv, normals, face_material) of all parts."""
        V, F, UV, N, M = [], [], [], [], []
        off = 0
        for p in self.parts:
            V.append(p.vertices)
            F.append(p.faces + off)
            UV.append(p.uv)
            N.append(p.normals)
            M.append(np.full(len(p.faces), p.material, dtype=np.int32))
            off += len(p.vertices)
        return (np.concatenate(V), np.concatenate(F), np.concatenate(UV), np.concatenate(N),
                np.concatenate(M))

    def build(self) -> PackedScene:
        V, F, UV, N, M = self.mesh_arrays()
        nmat = len(self.textures)
        maxl = max(len(t.levels) for t in self.textures)
        off = np.zeros((nmat, maxl), np.int64)
        tw = np.zeros((nmat, maxl), np.int32)
        th = np.zeros((nmat, maxl), np.int32)
        chunks, pos = [], 0
        for i, t in enumerate(self.textures):
            for j, lev in enumerate(t.levels):
                off[i, j] = pos
                th[i, j], tw[i, j] = lev.shape[:2]
                flat = np.ascontiguousarray(lev).reshape(-1)
                chunks.append(flat)
                pos += flat.size
        return PackedScene(
            vertices=np.ascontiguousarray(V, np.float32), faces=np.ascontiguousarray(F, np.uint32),
            uv=np.ascontiguousarray(UV, np.float32), normals=np.ascontiguousarray(N, np.float32),
            face_material=np.ascontiguousarray(M, np.int32), tex_data=np.concatenate(chunks),
            tex_offset=off, tex_w=tw, tex_h=th,
            tex_levels=np.array([len(t.levels) for t in self.textures], np.int32),
            mat_texel=np.array([t.texel_m for t in self.textures], np.float32),
            mat_wrap=np.array([t.wrap for t in self.textures], np.uint8), lut=SRGB_LUT)

    def raycasting_scene(self):
        """An Open3D ``RaycastingScene`` (Embree BVH) of all triangles, one geometry."""
        import open3d as o3d
        import open3d.core as o3c

        V, F, *_ = self.mesh_arrays()
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3c.Tensor(np.ascontiguousarray(V, np.float32)),
                         o3c.Tensor(np.ascontiguousarray(F, np.uint32)))
        return sc

    def vertex_colours(self) -> np.ndarray:
        """sRGB uint8 albedo at every vertex (level-0 nearest texel), for scene.ply."""
        out = []
        for p in self.parts:
            t = self.textures[p.material]
            img = t.levels[0]
            h, w = img.shape[:2]
            u, v = p.uv[:, 0], p.uv[:, 1]
            if t.wrap:
                u, v = np.mod(u, 1.0), np.mod(v, 1.0)
            x = np.clip((u * w).astype(int), 0, w - 1)
            y = np.clip((v * h).astype(int), 0, h - 1)
            out.append(img[y, x])
        return np.concatenate(out).astype(np.uint8)


# --- primitives ------------------------------------------------------------------------------

def grid_faces(ny: int, nx: int) -> np.ndarray:
    """Two triangles per cell of an ny×nx vertex grid (row-major), consistently wound."""
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int64)


def heightfield(x0: float, y0: float, dx: float, dy: float, Z: np.ndarray, material: int,
                tex_size_m: tuple[float, float], name: str = "floor") -> Part:
    """A height field z = Z[j, i] at (x0 + i dx, y0 + j dy); uv = (x - x0, y - y0) / tex_size_m."""
    ny, nx = Z.shape
    xs = x0 + dx * np.arange(nx)
    ys = y0 + dy * np.arange(ny)
    X, Y = np.meshgrid(xs, ys)
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    gy, gx = np.gradient(Z, dy, dx)
    N = np.stack([-gx.ravel(), -gy.ravel(), np.ones(Z.size)], axis=1)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    UV = np.stack([(X.ravel() - x0) / tex_size_m[0], (Y.ravel() - y0) / tex_size_m[1]], axis=1)
    return Part(V, grid_faces(ny, nx), UV, N, material, name)


def quad(origin: np.ndarray, right: np.ndarray, down: np.ndarray, material: int,
         uv_extent: tuple[float, float] = (1.0, 1.0), name: str = "quad") -> Part:
    """A rectangle with corners origin, origin+right, origin+right+down, origin+down.

    Texture u runs along ``right`` and v along ``down`` (the texture's top-left texel is at
    ``origin``), so a printed image appears as seen from the side where right × down points away.
    """
    o, r, d = (np.asarray(a, float) for a in (origin, right, down))
    V = np.stack([o, o + r, o + r + d, o + d])
    n = np.cross(d, r)
    n /= np.linalg.norm(n)
    UV = np.array([[0, 0], [uv_extent[0], 0], [uv_extent[0], uv_extent[1]], [0, uv_extent[1]]], float)
    return Part(V, np.array([[0, 1, 2], [0, 2, 3]]), UV, np.tile(n, (4, 1)), material, name)


def box(T: np.ndarray, size: tuple[float, float, float], material: int, texel_extent_m: float,
        name: str = "box") -> Part:
    """A box of ``size`` (sx, sy, sz) m with its base centre at the origin of the pose T (4×4), z up."""
    sx, sy, sz = size
    hx, hy = sx / 2, sy / 2
    faces = [  # origin, right, down of each face (outward normal = down × right)
        ([-hx, hy, sz], [sx, 0, 0], [0, -sy, 0]),      # top
        ([-hx, -hy, sz], [sx, 0, 0], [0, 0, -sz]),     # -y side
        ([hx, hy, sz], [-sx, 0, 0], [0, 0, -sz]),      # +y side
        ([hx, -hy, sz], [0, sy, 0], [0, 0, -sz]),      # +x side
        ([-hx, hy, sz], [0, -sy, 0], [0, 0, -sz]),     # -x side
        ([-hx, -hy, 0], [sx, 0, 0], [0, sy, 0]),       # bottom
    ]
    parts = []
    for o, r, d in faces:
        ext = (np.linalg.norm(r) / texel_extent_m, np.linalg.norm(d) / texel_extent_m)
        parts.append(quad(np.array(o), np.array(r), np.array(d), material, ext))
    return transform_part(merge_parts(parts, material, name), T)


def sphere(centre: np.ndarray, radius: float, material: int, texel_extent_m: float, n_lat: int = 24,
           n_lon: int = 48, squash: float = 1.0, name: str = "sphere") -> Part:
    """A (z-squashed) sphere; uv = (longitude arc, latitude arc) / texel_extent_m, smooth normals."""
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    LON, LAT = np.meshgrid(lon, lat)
    P = np.stack([np.cos(LAT) * np.cos(LON), np.cos(LAT) * np.sin(LON), np.sin(LAT) * squash], -1)
    N = np.stack([np.cos(LAT) * np.cos(LON), np.cos(LAT) * np.sin(LON), np.sin(LAT) / squash], -1)
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    V = np.asarray(centre, float) + radius * P.reshape(-1, 3)
    UV = np.stack([LON.ravel() * radius, (np.pi / 2 - LAT.ravel()) * radius], 1) / texel_extent_m
    return Part(V, grid_faces(n_lat + 1, n_lon + 1), UV, N.reshape(-1, 3), material, name)


def cylinder(T: np.ndarray, radius: float, height: float, material: int, texel_extent_m: float,
             n_seg: int = 48, top_radius: float | None = None, name: str = "cylinder") -> Part:
    """A capped cylinder (or truncated cone when ``top_radius`` differs) standing on the pose T's origin, z up."""
    rt = radius if top_radius is None else top_radius
    a = np.linspace(0, 2 * np.pi, n_seg + 1)
    c, s = np.cos(a), np.sin(a)
    # Side: two rings.
    ring0 = np.stack([radius * c, radius * s, np.zeros_like(a)], 1)
    ring1 = np.stack([rt * c, rt * s, np.full_like(a, height)], 1)
    slope = (radius - rt) / height
    ns = np.stack([c, s, np.full_like(a, slope)], 1)
    ns /= np.linalg.norm(ns, axis=1, keepdims=True)
    side_V = np.concatenate([ring0, ring1])
    side_N = np.concatenate([ns, ns])
    side_UV = np.concatenate([np.stack([a * radius, np.full_like(a, height)], 1),
                              np.stack([a * radius, np.zeros_like(a)], 1)]) / texel_extent_m
    side = Part(side_V, grid_faces(2, n_seg + 1), side_UV, side_N, material)
    # Top cap as a fan.
    top_V = np.concatenate([[[0, 0, height]], ring1])
    top_F = np.stack([np.zeros(n_seg, int), np.arange(1, n_seg + 1), np.arange(2, n_seg + 2)], 1)
    top_UV = top_V[:, :2] / texel_extent_m
    top = Part(top_V, top_F, top_UV, np.tile([0, 0, 1.0], (len(top_V), 1)), material)
    return transform_part(merge_parts([side, top], material, name), T)


def merge_parts(parts: list[Part], material: int, name: str) -> Part:
    V, F, UV, N, off = [], [], [], [], 0
    for p in parts:
        V.append(p.vertices)
        F.append(p.faces + off)
        UV.append(p.uv)
        N.append(p.normals)
        off += len(p.vertices)
    return Part(np.concatenate(V), np.concatenate(F), np.concatenate(UV), np.concatenate(N), material, name)


def transform_part(p: Part, T: np.ndarray) -> Part:
    """The part moved by the rigid pose T (4×4)."""
    R, t = T[:3, :3], T[:3, 3]
    return Part(p.vertices @ R.T + t, p.faces, p.uv, p.normals @ R.T, p.material, p.name)


def write_mesh_ply(path, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of a triangle mesh (x y z float32, optional uchar colours, int32 faces), atomically."""
    from vbm.io.atomic import atomic_write_bytes

    n, m = len(vertices), len(faces)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              "property float x", "property float y", "property float z"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colours is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields += [("r", "u1"), ("g", "u1"), ("b", "u1")]
    header += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    vert = np.zeros(n, dtype=fields)
    vert["x"], vert["y"], vert["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if colours is not None:
        vert["r"], vert["g"], vert["b"] = colours[:, 0], colours[:, 1], colours[:, 2]
    face = np.zeros(m, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = faces
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    atomic_write_bytes(path, data)
