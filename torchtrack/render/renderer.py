"""Headless rasterisation of a triangle mesh into calibrated cameras with moderngl on EGL.

One ``Renderer`` owns the GL context, the shader programs, the vertex buffers and the framebuffers; create it
once and reuse it (context creation takes about half a second). All C views are drawn into one tall
framebuffer, view c in rows [c·H, (c+1)·H), and read back with one call per output.

Projection matches ``Camera.project`` exactly: the GL clip matrix is built from K (focal lengths, skew,
principal point) so that the window coordinate of pixel centre (u, v) is (u + ½, v + ½) inside the view's
viewport; GL's bottom-up rows are then read out top-down with no flip (v grows with the GL row index, which
mirrors the winding; nothing is culled so this does not matter). A pixel is covered when its centre is
inside a triangle (GL's rasterisation rule), which is what casting the pixel-centre ray gives.
"""

from __future__ import annotations

from typing import Sequence

import moderngl
import numpy as np
import torch

from torchtrack.camera import Camera, CameraSet
from torchtrack.core import InputError, small_sum

OUTPUTS = ("rgb", "mask", "depth", "tri_id")

_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;          // world -> clip of the current view
uniform vec4 z_row;        // third row of [R | t]: z_cam = dot(z_row, (x, 1))
in vec3 in_pos;
#ifdef WANT_RGB
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
out vec3 v_pos;
#endif
#ifdef WANT_DEPTH
out float v_z;
#endif
void main() {
    vec4 p = vec4(in_pos, 1.0);
    gl_Position = mvp * p;
#ifdef WANT_RGB
    v_normal = in_normal;
    v_color = in_color;
    v_pos = in_pos;
#endif
#ifdef WANT_DEPTH
    v_z = dot(z_row, p);
#endif
}
"""

_FRAGMENT_SHADER = """
#version 330
#ifdef WANT_RGB
uniform vec3 cam_center;
uniform vec3 light_dir;    // towards the light; (0, 0, 0) = headlight (towards the camera)
uniform float ambient;
in vec3 v_normal;
in vec3 v_color;
in vec3 v_pos;
layout(location = LOC_RGB) out vec4 f_rgb;
#endif
#ifdef WANT_TRI
uniform int id_offset;     // index of the draw's first triangle in the uploaded triangle list
layout(location = LOC_TRI) out int f_tri;
#endif
#ifdef WANT_DEPTH
in float v_z;
layout(location = LOC_DEPTH) out float f_depth;
#endif
void main() {
#ifdef WANT_RGB
    vec3 n = normalize(v_normal);
    vec3 l = dot(light_dir, light_dir) > 0.0 ? normalize(light_dir) : normalize(cam_center - v_pos);
    float shade = ambient + (1.0 - ambient) * abs(dot(n, l));   // two-sided Lambert
    f_rgb = vec4(clamp(v_color * shade, 0.0, 1.0), 1.0);
#endif
#ifdef WANT_TRI
    f_tri = gl_PrimitiveID + id_offset + 1;    // 0 = background (the clear value), read back as id - 1
#endif
#ifdef WANT_DEPTH
    f_depth = v_z;
#endif
}
"""

# Attachments in framebuffer order: (name, components, dtype).
_ATTACHMENTS = (("rgb", 4, "f1"), ("tri", 1, "i4"), ("depth", 1, "f4"))


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals (V, 3) (unit; zero for unused vertices) of a mesh (V, 3), (F, 3)."""
    v0, v1, v2 = vertices[faces].unbind(1)
    fn = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)          # length = 2 × area
    vn = torch.zeros_like(vertices)
    for k in range(3):
        vn.index_add_(0, faces[:, k], fn)
    return vn / vn.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def gl_projection(K: torch.Tensor, width: int, height: int, near: float, far: float) -> torch.Tensor:
    """(4, 4) float64 clip matrix acting on camera coordinates, for OpenCV K with pixel centres at integers.

    ndc_x = 2(u + ½)/W − 1, ndc_y = 2(v + ½)/H − 1 (v down = GL rows up, see the module docstring),
    ndc_z maps z_cam ∈ [near, far] to [−1, 1]; w = z_cam.
    """
    K = K.to(torch.float64)
    P = torch.zeros(4, 4, dtype=torch.float64)
    P[0, 0], P[0, 1], P[0, 2] = 2 * K[0, 0] / width, 2 * K[0, 1] / width, 2 * (K[0, 2] + 0.5) / width - 1
    P[1, 1], P[1, 2] = 2 * K[1, 1] / height, 2 * (K[1, 2] + 0.5) / height - 1
    P[2, 2], P[2, 3] = (far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


class Renderer:
    """Rasteriser for one image size.

    Args:
        width, height: image size in pixels; every camera passed to ``render`` must have this size.
        near, far: clipping planes in metres (z_cam).
        ambient: ambient fraction of the Lambert shading.
        light_dir: (3,) world direction towards a fixed light, or None for a headlight at each camera.
    """

    def __init__(self, width: int, height: int, near: float = 0.05, far: float = 100.0, ambient: float = 0.35,
                 light_dir=None):
        for field, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise InputError(None, field, f"expected a positive integer, got {v!r}")
        if not 0 < near < far:
            raise InputError(None, "near/far", f"need 0 < near < far, got near={near}, far={far}")
        self.width, self.height, self.near, self.far, self.ambient = width, height, near, far, float(ambient)
        self.light_dir = (0.0, 0.0, 0.0) if light_dir is None else tuple(float(x) for x in light_dir)
        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as e:  # the reason is in the message; there is no narrower exception type
            raise RuntimeError(f"cannot create a headless EGL OpenGL context: {e}") from e
        self.ctx.enable(moderngl.DEPTH_TEST)
        max_rb = min(self.ctx.info["GL_MAX_RENDERBUFFER_SIZE"], self.ctx.info["GL_MAX_VIEWPORT_DIMS"][1])
        self.max_views = max(1, max_rb // height)     # views per framebuffer pass
        self._programs: dict[tuple, moderngl.Program] = {}
        self._vaos: dict[tuple, moderngl.VertexArray] = {}
        self._buffers: dict[str, moderngl.Buffer] = {}
        self._fb_views = 0
        self._attachments: dict[str, moderngl.Renderbuffer | moderngl.Texture] = {}
        self._fbos: dict[tuple, moderngl.Framebuffer] = {}
        self._view_cache: tuple = (None, None)         # (calibration bytes, view matrices) of the last cameras

    # ------------------------------------------------------------------ public
    def render(self, vertices: torch.Tensor, faces: torch.Tensor, cameras: CameraSet | Sequence[Camera] | Camera,
               colors: torch.Tensor | None = None, background: torch.Tensor | None = None,
               normals: torch.Tensor | None = None, outputs: Sequence[str] = OUTPUTS,
               window: tuple[torch.Tensor, torch.Tensor, int, int] | None = None,
               cull_back_faces: bool = False) -> dict[str, torch.Tensor]:
        """Render the mesh into every camera, or only into one window of each.

        Args:
            vertices: (V, 3) world coordinates.  faces: (F, 3) vertex indices (triangle id = row index).
            cameras: C cameras of size (width, height).
            colors: (V, 3) per-vertex colours in [0, 1] (default mid grey); used for "rgb" only.
            background: (C, H, W, 3) uint8 images behind the mesh in "rgb" (default black).
            normals: (V, 3) vertex normals for shading (default: area-weighted from the mesh).
            outputs: any of "rgb", "mask", "depth", "tri_id"; only these are computed.
            window: optional (x0 (C,), y0 (C,), w, h): render and read back only pixels u ∈ [x0, x0 + w),
                v ∈ [y0, y0 + h) of view c (one window size for all views, inside the image). The outputs are
                then (C, h, w) crops of the full render, at a fraction of the rasterisation and read-back cost
                (the tracker's windows around the silhouettes). Equal to the full render's crops but for a few
                pixels on triangle edges: the rasteriser's sub-pixel snapping depends on the viewport offset (7
                of 606 264 window pixels differed on four S4-synth views). The same window and view order give
                the same pixels every time.
            cull_back_faces: draw into each view only the triangles that face its camera, (X_c − v0)·n > 0 with
                n = (v1 − v0) × (v2 − v0) (counter-clockwise = outward, as trimesh builds them). For a closed,
                outward-oriented mesh seen from outside this changes no pixel and halves the triangles the
                rasteriser processes; an open or inward mesh loses its back faces.
        Returns: dict with the requested of
            rgb (C, H, W, 3) uint8, mask (C, H, W) bool, depth (C, H, W) float32 z_cam in metres (+inf on
            background), tri_id (C, H, W) int32 (−1 on background). Row = v, column = u. With ``window``,
            H, W are its h, w.
        """
        if self.ctx is None:
            raise RuntimeError("Renderer.render: this renderer was released")
        cams = CameraSet.of(cameras)
        C, H, W = len(cams), self.height, self.width
        outputs = tuple(outputs)
        bad = [o for o in outputs if o not in OUTPUTS]
        if not outputs or bad:
            raise InputError(None, "outputs", f"expected a non-empty subset of {OUTPUTS}, got {outputs}")
        for c, cam in enumerate(cams):
            if (cam.width, cam.height) != (W, H):
                raise InputError(None, f"cameras[{c}]", f"image size {cam.width}×{cam.height} differs from the "
                                                        f"renderer's {W}×{H}")
        vertices, faces = _check_mesh(vertices, faces)
        x0s, y0s, w, h = self._check_window(window, C)
        if background is not None and window is not None:
            raise InputError(None, "background", "a background cannot be combined with a window")
        V = vertices.shape[0]
        want_rgb = "rgb" in outputs
        want_depth = "depth" in outputs
        want_tri = "tri_id" in outputs or ("mask" in outputs and not want_rgb and not want_depth)
        if want_rgb:
            colors = _check_vertex_array(colors, V, "colors", default=0.6, lo=0.0, hi=1.0)
            normals = vertex_normals(vertices, faces) if normals is None else _check_vertex_array(normals, V,
                                                                                                   "normals")
            if background is not None:
                if not isinstance(background, torch.Tensor) or background.dtype != torch.uint8 \
                        or tuple(background.shape) != (C, H, W, 3):
                    raise InputError(None, "background", f"expected a uint8 tensor of shape {(C, H, W, 3)}, got "
                                                         f"{getattr(background, 'dtype', type(background))} "
                                                         f"{tuple(getattr(background, 'shape', ()))}")
        kinds = tuple(k for k, flag in (("rgb", want_rgb), ("tri", want_tri), ("depth", want_depth)) if flag)

        draws = [(0, faces.shape[0])] * C                    # (first triangle, count) per view
        face_ids = None                                      # uploaded triangle -> mesh triangle (culled)
        if cull_back_faces:
            v0, v1, v2 = vertices.index_select(0, faces.reshape(-1)).reshape(-1, 3, 3).unbind(1)
            n = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)                            # (F, 3)
            front = (n @ cams.centers.to(n.dtype).T - small_sum(n * v0, keepdim=True)).T > 0   # (C, F)
            counts = front.sum(1).tolist()
            draws = [(sum(counts[:c]), counts[c]) for c in range(C)]
            face_ids = front.nonzero()[:, 1]                 # view-major, as the draws take them
            faces = faces.index_select(0, face_ids)
        # this renderer's context made current for the GL calls (another renderer created in this thread since
        # would otherwise take them)
        with self.ctx:
            self._upload(vertices, faces, normals if want_rgb else None, colors if want_rgb else None)
            prog = self._program(kinds)
            vao = self._vao(kinds, prog)
            mvp, z_row = self._view_matrices(cams)

            np_dtype = {"f1": np.uint8, "i4": np.int32, "f4": np.float32}
            spec = {name: (comps, dtype) for name, comps, dtype in _ATTACHMENTS}
            raw = {k: np.empty((C, h, w, spec[k][0]), dtype=np_dtype[spec[k][1]]) for k in kinds}
            for start in range(0, C, self.max_views):
                n = min(self.max_views, C - start)
                fbo = self._framebuffer(kinds, min(C, self.max_views))
                fbo.use()
                fbo.scissor = None if window is None else (0, 0, w, n * h)     # clear only what is read back
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                if want_rgb and background is not None:
                    # The background goes straight into the colour attachment (alpha 0 = not the mesh).
                    bg = np.zeros((n, H, W, 4), dtype=np.uint8)
                    bg[..., :3] = background[start:start + n].numpy()
                    self._attachments["rgb"].write(bg, viewport=(0, 0, W, n * H))
                for i in range(n):
                    c = start + i
                    # view c's pixel (x0 + j, y0 + i') lands at framebuffer pixel (j, i·h + i'): shift the viewport
                    fbo.viewport = (-x0s[c], i * h - y0s[c], W, H)
                    fbo.scissor = (0, i * h, w, h)
                    prog["mvp"].write(mvp[c].T.contiguous().numpy().tobytes())
                    if want_tri:
                        prog["id_offset"].value = draws[c][0]
                    if want_depth:
                        prog["z_row"].value = tuple(z_row[c].tolist())
                    if want_rgb:
                        prog["cam_center"].value = tuple(cams.centers[c].tolist())
                    first, count = draws[c]
                    if count:
                        vao.render(moderngl.TRIANGLES, vertices=count * 3, first=first * 3)
                fbo.scissor = None
                for a, k in enumerate(kinds):
                    comps, dtype = spec[k]
                    fbo.read_into(raw[k][start:start + n], viewport=(0, 0, w, n * h), components=comps, attachment=a,
                                  dtype=dtype, alignment=1)
        raw = {k: torch.from_numpy(v) for k, v in raw.items()}

        if want_tri:
            if face_ids is None:
                tri = raw["tri"][..., 0].sub_(1)
            else:                                            # uploaded triangle + 1 -> the mesh's triangle
                ids = raw["tri"][..., 0]
                lut = torch.cat([face_ids.new_tensor([-1]), face_ids]).to(torch.int32)
                tri = lut.index_select(0, ids.reshape(-1)).reshape(ids.shape)
            mask = tri >= 0
        elif want_rgb:
            mask = raw["rgb"][..., 3] > 0
        else:
            mask = raw["depth"][..., 0] > 0     # visible fragments have z_cam ≥ near > 0; the clear value is 0
        out: dict[str, torch.Tensor] = {}
        if want_rgb:
            out["rgb"] = raw["rgb"][..., :3].contiguous()
        if "mask" in outputs:
            out["mask"] = mask
        if want_depth:
            out["depth"] = raw["depth"][..., 0].masked_fill_(~mask, float("inf"))
        if "tri_id" in outputs:
            out["tri_id"] = tri
        return out

    def release(self) -> None:
        """Free the GL context and everything in it (the renderer is unusable afterwards; a second call does
        nothing)."""
        if self.ctx is None:
            return
        with self.ctx:
            for group in (self._vaos, self._fbos, self._attachments, self._buffers, self._programs):
                for obj in group.values():
                    obj.release()
                group.clear()
        self.ctx.release()
        self.ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    # ------------------------------------------------------------------ internals
    def _check_window(self, window, C: int) -> tuple[list[int], list[int], int, int]:
        """(x0 list, y0 list, w, h) of a ``render`` window (the full image when None); InputError if malformed."""
        if window is None:
            return [0] * C, [0] * C, self.width, self.height
        try:
            x0, y0, w, h = window
            x0 = [int(v) for v in torch.as_tensor(x0).reshape(-1).tolist()]
            y0 = [int(v) for v in torch.as_tensor(y0).reshape(-1).tolist()]
            w, h = int(w), int(h)
        except (TypeError, ValueError):
            raise InputError(None, "window", "expected (x0 (C,), y0 (C,), w, h)") from None
        if len(x0) != C or len(y0) != C:
            raise InputError(None, "window", f"expected {C} origins per axis, got {len(x0)} and {len(y0)}")
        if not (0 < w <= self.width and 0 < h <= self.height) or min(x0) < 0 or min(y0) < 0 \
                or max(x0) + w > self.width or max(y0) + h > self.height:
            raise InputError(None, "window", f"windows of {w}×{h} at x0={x0}, y0={y0} must lie inside the "
                                             f"{self.width}×{self.height} image")
        return x0, y0, w, h

    def _view_matrices(self, cams: CameraSet) -> tuple[torch.Tensor, torch.Tensor]:
        """Per view: world → clip (C, 4, 4) float32 and the z_cam row (C, 4) float32 (cached per calibration:
        a tracker renders the same cameras several times per frame)."""
        key = (cams._K64.numpy().tobytes(), cams._R64.numpy().tobytes(), cams._t64.numpy().tobytes())
        if self._view_cache[0] != key:
            self._view_cache = (key, self._compute_view_matrices(cams))
        return self._view_cache[1]

    def _compute_view_matrices(self, cams: CameraSet) -> tuple[torch.Tensor, torch.Tensor]:
        C = len(cams)
        Rt = torch.zeros(C, 4, 4, dtype=torch.float64)
        Rt[:, :3, :3], Rt[:, :3, 3], Rt[:, 3, 3] = cams._R64, cams._t64, 1.0
        P = torch.stack([gl_projection(cam._K64, self.width, self.height, self.near, self.far) for cam in cams])
        return (P @ Rt).float(), Rt[:, 2].float()

    def _program(self, kinds: tuple[str, ...]) -> moderngl.Program:
        if kinds not in self._programs:
            defines = "".join(f"#define WANT_{k.upper()}\n#define LOC_{k.upper()} {i}\n" for i, k in enumerate(kinds))
            vs = _VERTEX_SHADER.replace("#version 330\n", "#version 330\n" + defines, 1)
            fs = _FRAGMENT_SHADER.replace("#version 330\n", "#version 330\n" + defines, 1)
            prog = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
            if "rgb" in kinds:
                prog["ambient"].value = self.ambient
                prog["light_dir"].value = self.light_dir
            self._programs[kinds] = prog
        return self._programs[kinds]

    def _vao(self, kinds, prog) -> moderngl.VertexArray:
        if kinds not in self._vaos:
            content = [(self._buffers["pos"], "3f", "in_pos")]
            if "rgb" in kinds:
                content += [(self._buffers["normal"], "3f", "in_normal"), (self._buffers["color"], "3f", "in_color")]
            self._vaos[kinds] = self.ctx.vertex_array(prog, content, index_buffer=self._buffers["index"],
                                                      index_element_size=4)
        return self._vaos[kinds]

    def _upload(self, vertices, faces, normals, colors) -> None:
        """Write the mesh into the GL buffers, growing (and dropping the VAOs of) any that are too small."""
        arrays = {"pos": vertices.detach().to(torch.float32), "index": faces.to(torch.int32)}
        if normals is not None:
            arrays["normal"] = normals.detach().to(torch.float32)
            arrays["color"] = colors.detach().to(torch.float32)
        for key in ("pos", "index", "normal", "color"):       # all exist so that every VAO can be built
            data = arrays.get(key)
            nbytes = data.numel() * 4 if data is not None else 0
            buf = self._buffers.get(key)
            if buf is None or buf.size < max(nbytes, 4):
                if buf is not None:
                    buf.release()
                self._buffers[key] = self.ctx.buffer(reserve=max(2 * nbytes, 1024))
                for vao in self._vaos.values():
                    vao.release()
                self._vaos.clear()
            if data is not None:
                self._buffers[key].write(data.contiguous().numpy().tobytes())

    def _framebuffer(self, kinds, views: int) -> moderngl.Framebuffer:
        if views != self._fb_views:                      # a new number of views: reallocate everything
            for obj in list(self._fbos.values()) + list(self._attachments.values()):
                obj.release()
            self._fbos.clear()
            self._attachments.clear()
            self._fb_views = views
        size = (self.width, self.height * views)
        if kinds not in self._fbos:
            for name, comps, dtype in _ATTACHMENTS:
                if name in kinds and name not in self._attachments:
                    make = self.ctx.texture if name == "rgb" else self.ctx.renderbuffer   # rgb: writable
                    self._attachments[name] = make(size, components=comps, dtype=dtype)
            if "zbuf" not in self._attachments:
                self._attachments["zbuf"] = self.ctx.depth_renderbuffer(size)
            self._fbos[kinds] = self.ctx.framebuffer(color_attachments=[self._attachments[k] for k in kinds],
                                                     depth_attachment=self._attachments["zbuf"])
        return self._fbos[kinds]


def _check_mesh(vertices, faces) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(vertices, torch.Tensor) or not vertices.is_floating_point() or vertices.ndim != 2 \
            or vertices.shape[1] != 3:
        raise InputError(None, "vertices", f"expected a float tensor (V, 3), got "
                                           f"{tuple(getattr(vertices, 'shape', ()))}")
    if not torch.isfinite(vertices).all():
        raise InputError(None, "vertices", "contains NaN or infinite values")
    if not isinstance(faces, torch.Tensor) or faces.is_floating_point() or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(None, "faces", f"expected an integer tensor (F, 3), got {tuple(getattr(faces, 'shape', ()))}")
    if faces.numel() == 0:
        raise InputError(None, "faces", "the mesh has no triangles")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise InputError(None, "faces", f"vertex indices must lie in [0, {vertices.shape[0]})")
    return vertices.detach().cpu(), faces.detach().cpu().long()


def _check_vertex_array(x, V, field, default=None, lo=None, hi=None) -> torch.Tensor:
    if x is None:
        return torch.full((V, 3), float(default))
    if not isinstance(x, torch.Tensor) or not x.is_floating_point() or tuple(x.shape) != (V, 3):
        raise InputError(None, field, f"expected a float tensor of shape {(V, 3)}, got "
                                      f"{tuple(getattr(x, 'shape', ()))}")
    if not torch.isfinite(x).all():
        raise InputError(None, field, "contains NaN or infinite values")
    if lo is not None and (x.min() < lo or x.max() > hi):
        raise InputError(None, field, f"values must lie in [{lo}, {hi}]")
    return x.detach().cpu()
