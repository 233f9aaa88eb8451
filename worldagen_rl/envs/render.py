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

Rendering only what is read: a policy that reads frames only at some steps
(the chunk executor, :class:`~worldagen_rl.transforms.multistep.UnitChunkExecutor`,
plans once per unit) writes :data:`~worldagen_rl.keys.RENDER_KEY` beside each
action, False where the observation that step returns will not be read. Each
env reads it in its step (:func:`render_requested`; absent means render, so
every other caller is unchanged) and, where False, skips its camera render and
gives the last rendered frame again, so that specs and shapes stay fixed and
the physics is untouched: robosuite and LIBERO through :class:`CameraGate`,
gymnasium-robotics in :class:`~worldagen_rl.envs.gym_robotics.MujocoCameras`.
Resets always render. :class:`RenderFlag` declares the key as an input of an
env, which is what carries it into the workers of a
:class:`~torchrl.envs.ParallelEnv` (a :class:`~torchrl.envs.SerialEnv` hands
its sub-envs the whole action tensordict; a ParallelEnv only the keys its
workers' specs declare).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase, Transform, TransformedEnv

from worldagen_rl.keys import RENDER_KEY

__all__ = [
    "CameraGate",
    "cluster_visual_meshes",
    "EXPENSIVE_SCENE_FLAGS",
    "RenderFlag",
    "fast_render_model",
    "fast_render_scene",
    "fast_render_robosuite",
    "make_robosuite_context_current",
    "render_on_request",
    "render_requested",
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


def cluster_visual_meshes(model: mujoco.MjModel, cells: int) -> tuple[int, int]:
    """Fewer triangles for the meshes that are only drawn: vertex clustering on a grid, in place.

    On a CPU renderer a frame of a scene with heavy meshes costs its
    triangles, whatever the image size: LIBERO-Object's scanned groceries,
    basket and robot are 308k visual triangles and 120 ms per 64 px frame on
    llvmpipe. Each mesh used only by geoms that collide with nothing
    (``contype == conaffinity == 0``: the visual geoms) is cut into a grid of
    ``cells`` cells along its longest side; every vertex of a cell is replaced
    by the first vertex of that cell (an existing vertex, so its normal and
    texture coordinates stay valid), and the triangles that collapse or repeat
    are dropped. The kept triangles are written at the start of the mesh's
    face block and ``mesh_facenum`` shrinks; vertices, collision meshes, their
    convex hulls and the physics are untouched. Written by hand: no MuJoCo or
    registry function decimates a compiled model's meshes while keeping its
    vertex, normal and texture indices.

    A GL context made afterwards draws the fewer triangles (one that exists
    must be rebuilt: :func:`fast_render_robosuite` does it).

    Args:
        model: the raw MuJoCo model.
        cells: grid cells along each mesh's longest side (LIBERO's recipes use
            32: 72% fewer triangles on LIBERO-Object, a mean pixel change of
            1.8 / 255 at 64 px; ``docs/libero.md``).

    Returns:
        ``(triangles before, triangles after)`` over the meshes it changed.

    Examples:
        A tetrahedron with a fifth vertex near its second: on a grid of 4 cells
        the two merge, and the faces through the fifth collapse or repeat.

        >>> import mujoco
        >>> xml = ('<mujoco><asset><mesh name="m" vertex="0 0 0  1 0 0  0 1 0  0 0 1  0.9 0.05 0.05" '
        ...        'face="0 2 1  0 1 3  0 3 2  1 2 4  4 2 3  1 4 3"/></asset><worldbody>'
        ...        '<geom type="mesh" mesh="m" contype="0" conaffinity="0"/></worldbody></mujoco>')
        >>> model = mujoco.MjModel.from_xml_string(xml)
        >>> cluster_visual_meshes(model, cells=4)
        (6, 4)
    """
    if cells < 1:
        raise ValueError(f"cluster_visual_meshes: cells must be at least 1, got {cells}")
    mesh_geoms = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    drawn_only = set(model.geom_dataid[mesh_geoms & ~collides].tolist()) - set(
        model.geom_dataid[mesh_geoms & collides].tolist())
    before = after = 0
    for mesh in sorted(drawn_only):
        first_vert, verts = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        first_face, faces = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        points = model.mesh_vert[first_vert:first_vert + verts]
        low = points.min(0)
        size = max(float((points.max(0) - low).max()) / cells, 1e-12)
        cell = np.minimum(np.floor((points - low) / size).astype(np.int64), cells)
        _, first, which = np.unique((cell[:, 0] * (cells + 1) + cell[:, 1]) * (cells + 1) + cell[:, 2],
                                    return_index=True, return_inverse=True)
        corners = first[which.reshape(-1)][model.mesh_face[first_face:first_face + faces]]
        whole = ((corners[:, 0] != corners[:, 1]) & (corners[:, 1] != corners[:, 2])
                 & (corners[:, 0] != corners[:, 2]))
        # one triangle per set of corners and winding: rotate each so that its smallest corner comes first
        rolled = corners[whole]
        shift = rolled.argmin(1)
        rolled = np.take_along_axis(rolled, (np.arange(3)[None] + shift[:, None]) % 3, axis=1)
        _, unique = np.unique(rolled, axis=0, return_index=True)
        kept = np.flatnonzero(whole)[np.sort(unique)]
        block = slice(first_face, first_face + len(kept))
        model.mesh_face[block] = corners[kept]
        model.mesh_facenormal[block] = model.mesh_facenormal[first_face:first_face + faces][kept]
        if model.mesh_texcoordadr[mesh] >= 0:
            model.mesh_facetexcoord[block] = model.mesh_facetexcoord[first_face:first_face + faces][kept]
        model.mesh_facenum[mesh] = len(kept)
        before, after = before + int(faces), after + len(kept)
    return before, after


def fast_render_robosuite(sim, *, mesh_cells: int | None = None) -> None:
    """Fast-render mode for a robosuite ``MjSim`` whose offscreen context exists.

    Sets ``offsamples = 0``, frees and rebuilds the GL context so that it is
    made without multisampling, and turns off the expensive scene flags. A
    sim without an offscreen context (no camera rendered) is left alone.

    Args:
        sim: ``robosuite_env.sim`` (a ``robosuite.utils.binding_utils.MjSim``).

    Keyword Args:
        mesh_cells: also draw the visual meshes with fewer triangles
            (:func:`cluster_visual_meshes` on a grid of this many cells), before the
            context is rebuilt. Defaults to ``None`` (the meshes as they are).
    """
    context = getattr(sim, "_render_context_offscreen", None)
    fast_render_model(sim.model._model)
    if mesh_cells is not None and context is not None:
        cluster_visual_meshes(sim.model._model, mesh_cells)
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


# --------------------------------------------------------------------------- rendering only what is read


def render_requested(tensordict: TensorDictBase | None) -> bool:
    """Whether the step of ``tensordict`` (an unbatched env's input) must render: its
    :data:`~worldagen_rl.keys.RENDER_KEY`, True where absent.

    Examples:
        >>> from tensordict import TensorDict
        >>> render_requested(TensorDict({"action": torch.zeros(2)})), render_requested(None)
        (True, True)
        >>> render_requested(TensorDict({"render": torch.tensor([False])}))
        False
    """
    value = None if tensordict is None else tensordict.get(RENDER_KEY, None)
    return True if value is None else bool(value.all())


class CameraGate:
    """Lets a robosuite (or LIBERO) env skip its camera renders, giving the last frame again.

    Wraps the sensor of each camera's ``<camera>_image`` observable. While
    :attr:`render` is True the sensor renders as before; while False it
    returns the frame it rendered last. Nothing else changes: the observable
    keeps its own sampling clock (robosuite samples a camera at a fixed
    sub-step of each control step), so a frame rendered after skipped steps is
    the frame that rendering every step gives (disabling the observable
    instead, ``set_enabled(False)``, would restart that clock when enabled
    again and drop the image from the observation dict meanwhile). RGB only:
    a depth sensor that reads the render's cache is not gated.

    Args:
        robosuite_env: the robosuite environment (``RobosuiteEnv.sim_env``,
            LIBERO's ``OffScreenRenderEnv.env``), built with ``hard_reset=False``
            (a hard reset rebuilds the sensors).
        cameras: the cameras whose renders may be skipped.

    Attributes:
        render (bool): render at the next sensor update. Defaults to ``True``.
        frames_rendered (int): camera frames rendered so far.
    """

    def __init__(self, robosuite_env, cameras: Sequence[str]) -> None:
        self.render = True
        self.frames_rendered = 0
        for camera in cameras:
            name = f"{camera}_image"
            # robosuite has no public getter for an observable's sensor; modify_observable sets it (and calls
            # it once to read its shape, a render while self.render is True)
            sensor = robosuite_env._observables[name]._sensor
            robosuite_env.modify_observable(name, "sensor", self._gated(sensor))

    def _gated(self, sensor: Callable) -> Callable:
        last = None

        def gated(obs_cache):
            nonlocal last
            if self.render or last is None:
                last = sensor(obs_cache)
                self.frames_rendered += 1
            return last

        gated.__modality__ = sensor.__modality__  # what robosuite's @sensor decorator sets
        return gated


class RenderFlag(Transform):
    """Declares :data:`~worldagen_rl.keys.RENDER_KEY` as an input of the env it wraps.

    The key goes into the env's state spec (so that a
    :class:`~torchrl.envs.ParallelEnv` of such envs copies it into its
    workers with the action) and its observation spec: it is written True at
    every reset and after every step, so that what a policy does not set
    again the next step means "render", also in a ParallelEnv's buffers,
    which keep a key's last value. Put it in each worker
    (:func:`render_on_request`), not around the batched env.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = TransformedEnv(ContinuousActionVecMockEnv(), RenderFlag())
        >>> check_env_specs(env)
        >>> td = env.reset()
        >>> td["render"]
        tensor([True])
        >>> td["action"], td["render"] = env.action_spec.rand(), torch.tensor([False])
        >>> env.step(td)["next", "render"]  # the next step renders unless the policy says otherwise
        tensor([True])
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[RENDER_KEY])

    def _flag_spec(self, spec: Composite) -> Categorical:
        return Categorical(2, shape=(*spec.shape, 1), dtype=torch.bool, device=spec.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[RENDER_KEY] = self._flag_spec(observation_spec)
        return observation_spec

    def transform_state_spec(self, state_spec: Composite) -> Composite:
        state_spec[RENDER_KEY] = self._flag_spec(state_spec)
        return state_spec

    def _set(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(RENDER_KEY, torch.ones(*tensordict.shape, 1, dtype=torch.bool, device=tensordict.device))
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._set(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._set(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def render_on_request(factory: Callable[[], EnvBase]) -> TransformedEnv:
    """``factory()`` behind a :class:`RenderFlag`: a (picklable, with ``functools.partial``) worker of a batched
    env whose policy writes :data:`~worldagen_rl.keys.RENDER_KEY`.

    Examples:
        >>> from functools import partial
        >>> from torchrl.envs import SerialEnv
        >>> from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv
        >>> env = SerialEnv(2, partial(render_on_request, ContinuousActionVecMockEnv))
        >>> "render" in env.full_state_spec.keys()
        True
        >>> env.close(raise_if_closed=False)
    """
    return TransformedEnv(factory(), RenderFlag(), auto_unwrap=True)  # one TransformedEnv, as seeded_env's
