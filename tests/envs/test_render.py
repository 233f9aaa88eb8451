"""Fast-render helpers: MSAA off, shadows / reflections / skybox off, and the frames still show the scene."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco

from worldagen_rl.envs.render import EXPENSIVE_SCENE_FLAGS, fast_render_model, fast_render_scene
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


def test_fast_model_and_scene_still_show_the_scene():
    # as gym_robotics' cameras use them: the model before the renderer's GL context, the scene after
    model = mujoco.MjModel.from_xml_string(_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert fast_render_model(model).vis.quality.offsamples == 0
    renderer = mujoco.Renderer(model, height=32, width=32)
    try:
        fast_render_scene(renderer.scene)
        renderer.update_scene(data, camera="top")
        frame = renderer.render()
        assert all(renderer.scene.flags[f] == 0 for f in EXPENSIVE_SCENE_FLAGS)
    finally:
        renderer.close()
    red = (frame[..., 0].astype(int) - frame[..., 1]) > 100
    assert 0.03 < red.mean() < 0.5, "the frame lost the red box"
