"""Headless OpenGL rendering of cloth and colliders for the previews.

A z-buffered rasterizer (moderngl on an EGL context: Mesa's software ``llvmpipe`` on a machine
without a GPU or display) draws opaque, two-sided, lit cloth first, then the colliders
semi-transparent over it with the depth test on: a collider in front of the cloth lets it show
through, one behind it is hidden per pixel. A depth-only pass of the colliders before their
colour pass keeps only each pixel's nearest collider surface, so a concave body does not
darken where its layers overlap. Four-sample multisampling smooths the edges.

The camera maths (:class:`Camera`, :func:`frame_camera`) is numpy only; ``moderngl`` is
imported by :class:`Renderer` alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_MESH_VS = """
#version 330
uniform mat4 mvp;
uniform mat3 rotation;
uniform vec3 translation;
in vec3 in_pos;
in vec3 in_normal;
out vec3 v_normal;
out vec3 v_pos;
void main() {
    v_normal = rotation * in_normal;
    v_pos = rotation * in_pos + translation;
    gl_Position = mvp * vec4(v_pos, 1.0);
}
"""

# A key light from the camera's upper left, a fill light from the camera, a little specular.
# The back of a two-sided surface is lit with the flipped normal and a darker colour, so the
# inside of a garment reads as such.
_MESH_FS = """
#version 330
uniform vec3 color;
uniform vec3 back_color;
uniform float alpha;
uniform vec3 key_dir;
uniform vec3 eye;
in vec3 v_normal;
in vec3 v_pos;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    vec3 base = color;
    if (!gl_FrontFacing) { n = -n; base = back_color; }
    vec3 view = normalize(eye - v_pos);
    float key = max(dot(n, key_dir), 0.0);
    float fill = abs(dot(n, view));
    vec3 h = normalize(key_dir + view);
    float spec = 0.12 * pow(max(dot(n, h), 0.0), 24.0);
    f_color = vec4(base * (0.22 + 0.58 * key + 0.32 * fill) + spec, alpha);
}
"""

_LINE_VS = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
void main() { gl_Position = mvp * vec4(in_pos, 1.0); }
"""

_LINE_FS = """
#version 330
uniform vec4 color;
out vec4 f_color;
void main() { f_color = color; }
"""


def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


@dataclass(frozen=True)
class Camera:
    """A perspective camera.

    Attributes
    ----------
    eye, target : ndarray, shape (3,)
        Camera position and the point it looks at [m].
    up : ndarray, shape (3,)
        The scene's up direction (unit).
    fov : float
        Vertical field of view [deg].
    """

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov: float

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, true up, back) unit vectors of the view; ``back`` points at the eye."""
        back = _normalize(np.asarray(self.eye, float) - np.asarray(self.target, float))
        up = np.asarray(self.up, float)
        if abs(np.dot(back, up)) > 0.999:   # looking straight down or up: any horizontal
            up = np.roll(up, 1)
        right = _normalize(np.cross(up, back))
        return right, np.cross(back, right), back

    def matrix(self, aspect: float, near: float, far: float) -> np.ndarray:
        """The (4, 4) world-to-clip matrix (OpenGL conventions) for ``aspect = w / h``."""
        right, up, back = self.basis()
        eye = np.asarray(self.eye, float)
        view = np.eye(4)
        view[:3, :3] = np.stack([right, up, back])
        view[:3, 3] = -view[:3, :3] @ eye
        f = 1.0 / math.tan(math.radians(self.fov) / 2)
        proj = np.zeros((4, 4))
        proj[0, 0], proj[1, 1] = f / aspect, f
        proj[2, 2] = (far + near) / (near - far)
        proj[2, 3] = 2 * far * near / (near - far)
        proj[3, 2] = -1.0
        return proj @ view

    def depth_range(self, points: np.ndarray) -> tuple[float, float]:
        """(near, far) clip distances [m] that hold ``points`` (k, 3) with some slack."""
        _, _, back = self.basis()
        d = (np.asarray(self.eye, float) - np.asarray(points, float)) @ back
        far = max(float(d.max()), 1e-3) * 1.5 + 1e-3
        near = max(float(d.min()) * 0.5, far * 1e-4)
        return near, far


def view_direction(up: np.ndarray, azimuth: float, elevation: float) -> np.ndarray:
    """Unit vector from the target towards the eye.

    ``azimuth`` [deg] is measured about ``up`` from the first horizontal axis towards the
    second (x towards y for Z up, x towards -z for Y up: :func:`horizontal_axes`),
    ``elevation`` [deg] above the horizon.
    """
    e1, e2 = horizontal_axes(up)
    a, el = math.radians(azimuth), math.radians(elevation)
    return math.cos(el) * (math.cos(a) * e1 + math.sin(a) * e2) + math.sin(el) * up


def horizontal_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two horizontal unit axes forming a right-handed frame with ``up``: (x, y) for Z up,
    (x, -z) for Y up (the Y-up scene seen as if it were Z up)."""
    up = np.asarray(up, float)
    if abs(up[2]) > 0.5:
        return np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    return np.array([1.0, 0, 0]), np.array([0, 0, -1.0])


def frame_camera(points: np.ndarray, up: np.ndarray, azimuth: float, elevation: float,
                 fov: float, aspect: float, margin: float = 0.03,
                 target: np.ndarray | None = None) -> Camera:
    """The camera looking from ``azimuth``/``elevation`` that just holds ``points``.

    The eye is moved along the view direction until every point projects inside the image
    less ``margin`` (a fraction of the half-size) on each side; the target is first shifted
    across the view so that the points' projection is centred (unless ``target`` is given).

    Parameters
    ----------
    points : ndarray, shape (k, 3)
        What must be visible [m] (bounding-box corners of the shot are enough).
    up : ndarray, shape (3,)
        Scene up direction.
    azimuth, elevation, fov : float
        View direction and vertical field of view [deg].
    aspect : float
        Image width / height.
    margin : float
        Empty border as a fraction of the half-image.
    target : ndarray, shape (3,), optional
        A fixed point to look at.

    Returns
    -------
    Camera
    """
    p = np.asarray(points, float)
    up = _normalize(np.asarray(up, float))
    d = view_direction(up, azimuth, elevation)
    ty = math.tan(math.radians(fov) / 2) * (1 - margin)
    tx = ty * aspect
    fixed = target is not None
    c = np.asarray(target, float) if fixed else 0.5 * (p.min(axis=0) + p.max(axis=0))
    right, vup, back = Camera(c + d, c, up, fov).basis()   # the same for any target

    def distance(c: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        q = p - c
        x, y, z = q @ right, q @ vup, q @ back
        # a point at depth D - z must satisfy |x| <= tx (D - z): D >= z + |x| / tx
        dist = max(float(np.max(z + np.abs(x) / tx)), float(np.max(z + np.abs(y) / ty)), 1e-3)
        return dist, x, y, z

    dist, x, y, z = distance(c)
    for _ in range(0 if fixed else 8):
        # centre the projection: shift the target across the view by the mid-offset of the
        # projected extents, measured at the target's depth
        u, v = x / (dist - z), y / (dist - z)
        du, dv = 0.5 * (u.min() + u.max()), 0.5 * (v.min() + v.max())
        if abs(du) < 1e-6 and abs(dv) < 1e-6:
            break
        c = c + dist * (du * right + dv * vup)
        dist, x, y, z = distance(c)
    return Camera(c + dist * d, c, up, fov)


def flat_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unshared triangle corners (3m, 3) and their face normals, for faceted shading."""
    v = np.asarray(vertices, float)[np.asarray(faces).reshape(-1)]
    a, b, c = v[0::3], v[1::3], v[2::3]
    n = np.cross(b - a, c - a)
    return v, np.repeat(n, 3, axis=0)


@dataclass(frozen=True)
class Surface:
    """One triangle mesh to draw.

    Attributes
    ----------
    positions, normals : ndarray, shape (n, 3)
        Vertices [m] and their (not necessarily unit) normals.
    faces : ndarray, shape (m, 3), int
        Triangles, counter-clockwise from the front.
    color, back_color : tuple of 3 float
        Linear RGB in 0..1 of the front and back sides.
    alpha : float
        Opacity; < 1 makes it a collider drawn over the opaque surfaces.
    two_sided : bool
        False culls back faces (closed colliders show only their outside).
    key : hashable, optional
        Names the surface across renders so that its GPU buffers are kept: the triangles are
        uploaded once, the vertices again only if ``static`` is False (same vertex count).
    static : bool
        With a ``key``: the vertices never change either.
    pose : (R (3, 3), p (3,)), optional
        A rigid placement, world = R @ vertex + p (applied on the GPU, so a rigid collider
        that moves is still ``static``); None for vertices already in the world.
    """

    positions: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    color: tuple[float, float, float]
    back_color: tuple[float, float, float]
    alpha: float = 1.0
    two_sided: bool = True
    key: object = None
    static: bool = False
    pose: tuple[np.ndarray, np.ndarray] | None = None

    def world_positions(self) -> np.ndarray:
        """The vertices (n, 3) [m] placed by ``pose``."""
        if self.pose is None:
            return np.asarray(self.positions)
        R, p = self.pose
        return np.asarray(self.positions) @ np.asarray(R).T + p


class Renderer:
    """An offscreen OpenGL framebuffer of fixed size that renders :class:`Surface` lists.

    Parameters
    ----------
    width, height : int
        Image size [px].
    Raises
    ------
    RuntimeError
        If no OpenGL 3.3 context can be made (no EGL/Mesa library, no display either).
    """

    def __init__(self) -> None:
        self.ctx = create_context()
        ctx = self.ctx
        self._targets: dict[tuple, tuple] = {}   # (w, h, samples) -> (target, resolved)
        self._mesh_prog = ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS)
        self._line_prog = ctx.program(vertex_shader=_LINE_VS, fragment_shader=_LINE_FS)
        self._kept: dict[object, tuple] = {}   # key -> (vao, vbo, ibo, vertex count)

    def release(self) -> None:
        """Free the GL objects and the context."""
        self.ctx.release()

    def _target(self, size: tuple[int, int], samples: int):
        """(framebuffer drawn into, framebuffer read), made on first use: the same one
        without multisampling, else a multisampled one and its resolved copy."""
        key = (*size, samples)
        if key not in self._targets:
            ctx = self.ctx
            out = ctx.framebuffer(color_attachments=[ctx.renderbuffer(size, 4)],
                                  depth_attachment=None if samples else
                                  ctx.depth_renderbuffer(size))
            target = out if not samples else ctx.framebuffer(
                color_attachments=[ctx.renderbuffer(size, 4, samples=samples)],
                depth_attachment=ctx.depth_renderbuffer(size, samples=samples))
            self._targets[key] = (target, out)
        return self._targets[key]

    def _vao(self, s: Surface, made: list):
        """The vertex array of ``s``: kept across renders for a keyed surface, else made now
        and listed in ``made`` for release after the render."""
        ctx = self.ctx
        kept = self._kept.get(s.key) if s.key is not None else None
        if kept is not None and (s.static or kept[3] == len(s.positions)):
            vao, vbo, _, _ = kept
            if not s.static:
                vbo.write(_interleave(s))
            return vao
        vbo = ctx.buffer(_interleave(s))
        ibo = ctx.buffer(np.ascontiguousarray(s.faces, np.int32).tobytes())
        vao = ctx.vertex_array(self._mesh_prog, [(vbo, "3f 3f", "in_pos", "in_normal")],
                               index_buffer=ibo, index_element_size=4)
        if s.key is None:
            made += [vao, vbo, ibo]
        else:
            if kept is not None:
                for obj in kept[:3]:
                    obj.release()
            self._kept[s.key] = (vao, vbo, ibo, len(s.positions))
        return vao

    def render(self, size: tuple[int, int], camera: Camera, surfaces: list[Surface],
               lines: np.ndarray | None = None,
               line_color: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.25),
               background: tuple[float, float, float] = (1.0, 1.0, 1.0),
               samples: int = 4) -> np.ndarray:
        """Render one image.

        Parameters
        ----------
        size : (int, int)
            Image width and height [px].
        camera : Camera
        surfaces : list of Surface
            Opaque ones are drawn first, then the translucent ones (``alpha < 1``).
        lines : ndarray, shape (s, 2, 3), optional
            Segments drawn with the depth test (a ground grid) [m].
        line_color : RGBA in 0..1
        background : RGB in 0..1
        samples : int
            Multisampling samples per pixel (0 for none: sharper edges cost less).

        Returns
        -------
        ndarray, shape (height, width, 3), uint8
        """
        import moderngl

        ctx = self.ctx
        w, h = size
        pts = [s.world_positions() for s in surfaces]
        if lines is not None and len(lines):
            pts.append(np.asarray(lines).reshape(-1, 3))
        near, far = camera.depth_range(np.concatenate(pts) if pts else camera.target[None])
        mvp = camera.matrix(w / h, near, far)
        right, vup, back = camera.basis()
        key = _normalize(-0.45 * right + 0.75 * vup + 0.6 * back)
        prog = self._mesh_prog
        prog["mvp"].write(mvp.T.astype("f4").tobytes())   # GLSL matrices are column-major
        prog["key_dir"].value = tuple(key)
        prog["eye"].value = tuple(np.asarray(camera.eye, float))
        target, out = self._target((w, h), samples if samples > 1 else 0)
        target.use()
        ctx.clear(*background, 1.0)
        ctx.enable(moderngl.DEPTH_TEST | moderngl.BLEND)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        made = []
        opaque = [s for s in surfaces if s.alpha >= 1.0]
        clear = [s for s in surfaces if s.alpha < 1.0]
        try:
            ctx.depth_func = "<"
            for s in opaque:
                self._draw(self._vao(s, made), s)
            if lines is not None and len(lines):
                lp = self._line_prog
                lp["mvp"].write(mvp.T.astype("f4").tobytes())
                lp["color"].value = tuple(line_color)
                vbo = ctx.buffer(np.asarray(lines, np.float32).tobytes())
                vao = ctx.vertex_array(lp, [(vbo, "3f", "in_pos")])
                made += [vao, vbo]
                _masks(target, depth=False)
                vao.render(moderngl.LINES)
                _masks(target)
            vaos = [self._vao(s, made) for s in clear]
            # depth-only pass: the nearest translucent surface per pixel ...
            _masks(target, color=False)
            for vao, s in zip(vaos, clear):
                self._draw(vao, s)
            _masks(target)
            # ... then its colour alone (equal depth), blended once over what is behind it
            ctx.depth_func = "<="
            _masks(target, depth=False)
            for vao, s in zip(vaos, clear):
                self._draw(vao, s)
            _masks(target)
        finally:
            for obj in made:
                obj.release()
            ctx.disable(moderngl.CULL_FACE)
        if out is not target:   # resolve the samples
            ctx.copy_framebuffer(out, target)
        img = np.frombuffer(out.read(components=3), np.uint8).reshape(h, w, 3)
        return img[::-1].copy()   # GL's first row is the bottom one

    def _draw(self, vao, s: Surface) -> None:
        import moderngl

        prog = self._mesh_prog
        R, p = s.pose if s.pose is not None else (np.eye(3), np.zeros(3))
        prog["rotation"].write(np.asarray(R, "f4").T.copy().tobytes())   # column-major
        prog["translation"].value = tuple(float(c) for c in p)
        prog["color"].value = tuple(s.color)
        prog["back_color"].value = tuple(s.back_color)
        prog["alpha"].value = float(s.alpha)
        if s.two_sided:
            self.ctx.disable(moderngl.CULL_FACE)
        else:
            self.ctx.enable(moderngl.CULL_FACE)
        vao.render(moderngl.TRIANGLES)


def _masks(target, color: bool = True, depth: bool = True) -> None:
    """Set what the draws write; moderngl applies a framebuffer's masks when it is bound."""
    target.color_mask = (color,) * 4
    target.depth_mask = depth
    target.use()


def _interleave(s: Surface) -> bytes:
    data = np.hstack([np.asarray(s.positions, np.float32), np.asarray(s.normals, np.float32)])
    return np.ascontiguousarray(data).tobytes()


def create_context():
    """A standalone OpenGL 3.3 context: EGL first (no display needed), else the platform's
    default (GLX with a display). Raises ``RuntimeError`` naming what to install."""
    import moderngl

    errors = []
    for kwargs in ({"backend": "egl"}, {}):
        try:
            return moderngl.create_context(standalone=True, require=330, **kwargs)
        except Exception as exc:   # moderngl raises plain Exception for a missing library
            errors.append(f"{kwargs.get('backend', 'default')}: {exc}")
    raise RuntimeError("previews need an OpenGL 3.3 context and none could be made ("
                       + "; ".join(errors) + "); on Debian/Ubuntu install libegl1 and "
                       "libgl1-mesa-dri (software rendering, no GPU or display needed)")
