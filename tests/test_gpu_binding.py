"""Shader binding (issue 9's same-seed race): Blender's GPU context remembers the bound shader by
its address and skips the program switch when asked to bind that address again. A GPUShader freed
while bound leaves its address behind, and a new shader allocated there then runs the freed
program. ``gpu_renderer.bind_shader`` unbinds first; every kernel of the add-on binds through it."""
from __future__ import annotations

import numpy as np

from conftest import box_tets


def _marker_shader(value: float):
    """A compute shader that writes ``value`` into texel (0, 0) of img_out."""
    import gpu

    info = gpu.types.GPUShaderCreateInfo()
    info.image(0, "RGBA32F", "FLOAT_2D", "img_out", qualifiers={"WRITE"})
    info.local_group_size(1, 1, 1)
    info.compute_source("void main() { imageStore(img_out, ivec2(0), vec4(%.1f)); }" % value)
    return gpu.shader.create_from_info(info)


def test_bind_shader_runs_the_new_program_after_a_bound_shader_was_freed(blender):
    """150 rounds: compile 1 to 6 shaders, bind one of them (the previous round's bound shader
    has just been freed), dispatch it and read what it wrote. Each must run its own program.
    With a plain ``shader.bind()`` this Blender (5.0.1, llvmpipe) ran another (freed) program in 4
    to 9 of 150 rounds (four runs)."""
    import gpu

    from pbvr.addon.render import gpu_context
    from pbvr.addon.render.gpu_renderer import bind_shader

    def fn():
        out = gpu.types.GPUTexture((1, 1), format="RGBA32F")
        rng = np.random.default_rng(0)
        wrote = []
        for _ in range(150):
            shaders = [_marker_shader(float(i)) for i in range(int(rng.integers(1, 7)))]
            j = int(rng.integers(len(shaders)))
            s = shaders[j]
            bind_shader(s)
            s.image("img_out", out)
            gpu.compute.dispatch(s, 1, 1, 1)
            buf = out.read()
            buf.dimensions = 4
            wrote.append((j, float(np.asarray(buf)[0])))
            del shaders, s  # freed while bound: the hazard of the next round
        gpu.shader.unbind()
        return wrote

    wrote = gpu_context.run(fn)
    wrong = [(j, v) for j, v in wrote if v != j]
    assert not wrong, f"{len(wrong)} of {len(wrote)} dispatches ran another shader's program: {wrong[:5]}"


def _gl_use_program(program: int) -> None:
    """glUseProgram behind Blender's back (its EGL context is current inside gpu_context.run)."""
    import ctypes

    egl = ctypes.CDLL("libEGL.so.1")
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    ctypes.CFUNCTYPE(None, ctypes.c_uint)(egl.eglGetProcAddress(b"glUseProgram"))(program)


def test_a_stale_bound_shader_leaves_the_render_unchanged(blender):
    """The state the race left, made on purpose: Blender's context takes the renderer's init kernel
    for bound while GL runs another program (none, set behind its back; in the race, the freed
    shader's). The next dispatches must run the renderer's own kernels: the render equals one made
    without that state, bit for bit. With a plain ``shader.bind()`` the init dispatch is skipped
    and the tiles keep the previous dispatch's depths."""
    from pbvr.addon.render import ensemble, gpu_context
    from pbvr.addon.core import camera as C
    from pbvr.addon.core import streaming
    from pbvr.addon.core.mesh import VolumeMesh
    from pbvr.addon.core.transfer_function import TransferFunction

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(5, 5, 5), jitter=0.2)
    mesh = VolumeMesh(points=pts, cells={10: tets}, cell_ids={10: np.arange(len(tets))},
                      point_data={"s": np.exp(-np.sum(pts ** 2, axis=1))})
    tf = TransferFunction.from_colormap("viridis", (0, 1), opacity_points=[(0, 0.0), (1, 0.5)], unit_length=0.4)
    cam = C.frame_bounds(mesh.bounds, 32, 32)
    near, far = cam.clip_range(mesh.bounds)

    def renderer():
        vol = streaming.StreamVolume.build(mesh, mesh.scalar_field("s", None), tf)
        d = ensemble.StreamDraw(vol, cam.view_matrix(mesh.center), np.array([0.0, 0.0, 1.0]))
        return ensemble.EnsembleRenderer([d], cam, near, far, 2, shading="none", seed=3, max_tiles=3)

    def fn():
        images = []
        for stale in (False, True):
            r = renderer()
            r.step(5)
            if stale:
                r.shaders.init.bind()  # the context now takes init for bound ...
                _gl_use_program(0)  # ... while GL runs no program
            r.step(15)
            images.append(r.image().rgba)
        return images

    clean, stale = gpu_context.run(fn)
    assert np.array_equal(clean, stale), f"{int((clean != stale).any(-1).sum())} pixels differ"
    assert 0.1 < clean[..., 3].mean() < 0.3  # a render of the scene, not an empty image
