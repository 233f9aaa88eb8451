"""Fast-render helpers: MSAA off, shadows / reflections / skybox off, and the frames still show the scene."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

from worldagen_rl.envs.render import EXPENSIVE_SCENE_FLAGS, fast_render_gymnasium
from worldagen_rl.envs.robosuite_env import RobosuiteEnv

_XML = """
<mujoco>
  <visual><quality offsamples="4"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="true"/>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0"/>
    <geom type="plane" size="1 1 .1" rgba=".9 .9 .9 1"/>
    <geom type="box" pos="0 0 .2" size=".2 .2 .2" rgba="1 0 0 1"/>
  </worldbody>
</mujoco>
"""


def test_robosuite_fast_and_default_render_settings():
    fast = RobosuiteEnv("Lift", cameras=("agentview",), size=32, seed=0)
    slow = RobosuiteEnv("Lift", cameras=("agentview",), size=32, seed=0, fast_render=False)
    try:
        for env, fast_mode in ((fast, True), (slow, False)):
            context = env.sim_env.sim._render_context_offscreen
            assert (env.sim_env.sim.model._model.vis.quality.offsamples == 0) is fast_mode
            # robosuite's default scene draws shadows and reflections; the fast mode turns them off
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                assert bool(context.scn.flags[flag] == 0) is fast_mode
        a, b = fast.reset()[("observation", "image")], slow.reset()[("observation", "image")]
        # the same scene, without anti-aliasing and shadows: close on average, not identical
        diff = (a.float() - b.float()).abs()
        assert 0 < diff.mean() < 25
    finally:
        fast.close()
        slow.close()


def test_fast_render_gymnasium_before_and_after_the_viewer_exists():
    for viewer_first in (False, True):
        model = mujoco.MjModel.from_xml_string(_XML)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        renderer = MujocoRenderer(model, data, width=32, height=32, camera_name="top")
        if viewer_first:
            renderer.render("rgb_array")
        fast_render_gymnasium(renderer)
        fast_render_gymnasium(renderer)  # idempotent
        frame = renderer.render("rgb_array")
        viewer = renderer._viewers["rgb_array"]
        assert model.vis.quality.offsamples == 0
        assert all(viewer.scn.flags[f] == 0 for f in EXPENSIVE_SCENE_FLAGS)
        red = (frame[..., 0].astype(int) - frame[..., 1]) > 100
        assert 0.03 < red.mean() < 0.5, "the frame lost the red box"
