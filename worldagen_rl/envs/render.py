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
