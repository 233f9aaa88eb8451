"""Fast offscreen rendering for MuJoCo renderers (robosuite, gymnasium-robotics).

On a CPU renderer (Mesa llvmpipe behind ``MUJOCO_GL=egl``) the cost of a frame
is set by multisample anti-aliasing (``model.vis.quality.offsamples``), shadows
and reflections, not by the image size: turning them off makes Lift with two
64 px cameras about 4x faster and FrankaKitchen about 20x faster (see
``benchmarks/envs.py``). The helpers below do exactly that and nothing else:
the geometry, lights, materials and cameras are untouched.

``offsamples`` is read when the GL context (``mujoco.MjrContext``) is made, so
it must be set before the context exists, or the context must be rebuilt
(robosuite builds its context inside ``robosuite.make``). The scene flags are
read at every render.
"""

from __future__ import annotations

import mujoco

__all__ = [
    "EXPENSIVE_SCENE_FLAGS",
    "fast_render_model",
    "fast_render_scene",
    "fast_render_robosuite",
    "fast_render_gymnasium",
    "make_robosuite_context_current",
]

#: scene flags turned off by the fast mode: they cost most of a CPU frame.
EXPENSIVE_SCENE_FLAGS = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
)


def fast_render_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """Turns off multisample anti-aliasing of the offscreen buffer of ``model``.

    Takes effect for GL contexts made afterwards (see
    :func:`fast_render_robosuite` for a context that already exists).

    Args:
        model: the raw MuJoCo model.

    Returns:
        ``model``, changed in place.

    Examples:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        >>> fast_render_model(model).vis.quality.offsamples
        0
    """
    model.vis.quality.offsamples = 0
    return model


def fast_render_scene(scene: mujoco.MjvScene) -> mujoco.MjvScene:
    """Turns off shadows, reflections and the skybox of a MuJoCo scene.

    Args:
        scene: the ``mujoco.MjvScene`` a renderer draws (robosuite:
            ``sim._render_context_offscreen.scn``; gymnasium: ``viewer.scn``).

    Returns:
        ``scene``, changed in place.

    Examples:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        >>> scene = fast_render_scene(mujoco.MjvScene(model, maxgeom=10))
        >>> int(scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW])
        0
    """
    for flag in EXPENSIVE_SCENE_FLAGS:
        scene.flags[flag] = 0
    return scene


def fast_render_robosuite(sim) -> None:
    """Fast-render mode for a robosuite ``MjSim`` whose offscreen context exists.

    Sets ``offsamples = 0``, frees and rebuilds the GL context so that it is
    made without multisampling, and turns off the expensive scene flags. A
    sim without an offscreen context (no camera rendered) is left alone.

    Args:
        sim: ``robosuite_env.sim`` (a ``robosuite.utils.binding_utils.MjSim``).
    """
    context = getattr(sim, "_render_context_offscreen", None)
    fast_render_model(sim.model._model)
    if context is None:
        return
    context.gl_ctx.make_current()
    context.con.free()
    del context.con
    context._set_mujoco_context_and_buffers()
    fast_render_scene(context.scn)


def make_robosuite_context_current(sim) -> None:
    """Makes the GL context of a robosuite ``MjSim`` current, if it has one.

    robosuite renders into whatever context is current, and never makes its
    own current after creating it: with two robosuite envs in one process
    (or one env after another was closed) its frames come from the wrong, or
    a freed, context. Call this before each step or reset that renders.

    Args:
        sim: ``robosuite_env.sim``.
    """
    context = getattr(sim, "_render_context_offscreen", None)
    if context is not None:
        context.gl_ctx.make_current()


def fast_render_gymnasium(mujoco_renderer) -> None:
    """Fast-render mode for gymnasium's ``MujocoRenderer`` (``env.unwrapped.mujoco_renderer``).

    Sets ``offsamples = 0`` on its model; if its offscreen viewer already
    exists, rebuilds the viewer's GL context and turns off the expensive scene
    flags; otherwise the flags are applied when the viewer is first made (the
    renderer's ``_get_viewer`` is wrapped once).

    Args:
        mujoco_renderer: a ``gymnasium.envs.mujoco.mujoco_rendering.MujocoRenderer``.
    """
    fast_render_model(mujoco_renderer.model)
    viewers = getattr(mujoco_renderer, "_viewers", {})
    for viewer in viewers.values():
        _fast_gym_viewer(viewer)
    if getattr(mujoco_renderer, "_worldagen_fast", False):
        return
    get_viewer = mujoco_renderer._get_viewer

    def _get_fast_viewer(*args, **kwargs):
        viewer = get_viewer(*args, **kwargs)
        if not getattr(viewer, "_worldagen_fast", False):
            fast_render_scene(viewer.scn)
            viewer._worldagen_fast = True
        return viewer

    mujoco_renderer._get_viewer = _get_fast_viewer
    mujoco_renderer._worldagen_fast = True


def _fast_gym_viewer(viewer) -> None:
    if getattr(viewer, "_worldagen_fast", False):
        return
    con = getattr(viewer, "con", None)
    if con is not None:
        # the viewer's context was made with the old offsamples: rebuild it.
        viewer.make_context_current()
        con.free()
        viewer.con = mujoco.MjrContext(viewer.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, viewer.con)
    fast_render_scene(viewer.scn)
    viewer._worldagen_fast = True
