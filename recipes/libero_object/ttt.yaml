# TTT on LIBERO-Object's LIBERO-PRO perturbations (recipes/_base/libero_ttt.yaml):
#   MUJOCO_GL=egl .venv-libero/bin/python -m worldagen_rl ttt recipes/libero_object/ttt.yaml eval.policy=POLICY_FOLDER
base: [eval.yaml, ../_base/ttt_shipped.yaml, ../_base/libero_ttt.yaml]
