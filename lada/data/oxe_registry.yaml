# Open X-Embodiment registry: how each dataset's raw action maps to LaDA's canonical
# [dx, dy, dz, rx, ry, rz, g] (metres and radians per control step, gripper 1 = close, 0 = open).
#
# Fields (see lada/data/oxe.py:OxeEntry, which validates them):
#   weight            sampling weight in OpenVLA's `oxe_magic_soup` mixture (1.0 for non-OXE entries)
#   included          false = excluded from the default mixture; `exclude_reason` says why
#   image_key / wrist_key / state_key / language_key   flat TFDS keys (wrist/state optional)
#   action_keys       flat keys concatenated (in order) into the raw action vector (T, D)
#   action_dim        D, checked against features.json and every record
#   translation       {index: [i, j, k], scale: metres per unit (null = unknown), sign: [+-1 x3]}
#   rotation          {index: [...], encoding: rpy | axis_angle | quat_xyzw | none,
#                      scale: radians per unit (null = unknown), sign: [+-1 x3]}
#   gripper           {index | key, convention: close_positive | open_positive | relative |
#                      constant_open | constant_closed, threshold}
#                      close_positive: raw > threshold means close; open_positive: raw > threshold
#                      means open; relative: +1 close / -1 open / 0 keep (made absolute per episode)
#   convert           generic (the fields above) | osc_pose (lada.actions.osc_to_canonical)
#   drop_first_step   drop step 0 (Bridge V2 stores an all-zero first action)
#
# Key layouts and gripper conventions follow OpenVLA's public OXE configs/transforms
# (prismatic/vla/datasets/rlds/oxe/{configs,transforms,mixtures}.py); metric units come from each
# dataset's own documentation. Where the units are not documented, the entry keeps its key layout
# (so a user who knows the scale only has to fill it in with `--entry my.yaml`) and is excluded.

# ------------------------------------------------------------------ included OXE datasets
fractal20220817_data:
  weight: 0.54087122203
  included: true
  source: "RT-1 action spec: world_vector metres, rotation_delta roll/pitch/yaw radians (base frame, as executed by SimplerEnv's RT-1 evaluation); gripper_closedness_action relative (+1 close, -1 open, 0 keep)"
  image_key: steps/observation/image
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta, steps/action/gripper_closedness_action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: 1.0}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: 1.0}
  gripper: {index: 6, convention: relative, threshold: 0.5}

bridge_orig:
  weight: 1.0
  included: true
  source: "BridgeData V2 (WidowX): 7-D delta end-effector [xyz metres, roll/pitch/yaw radians, gripper continuous 1 = open]; first step is all-zero"
  image_key: steps/observation/image_0
  language_key: steps/language_instruction
  state_key: steps/observation/state
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: 1.0}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: 1.0}
  gripper: {index: 6, convention: open_positive, threshold: 0.5}
  drop_first_step: true

taco_play:
  weight: 2.0
  included: true
  source: "CALVIN convention: rel_actions_world = world-frame tcp delta normalised and clipped to [-1, 1] with factor 50 (position, so 1 = 0.02 m) and 20 (euler orientation, 1 = 0.05 rad); gripper -1 close, +1 open"
  image_key: steps/observation/rgb_static
  wrist_key: steps/observation/rgb_gripper
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/rel_actions_world]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: 0.02}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: 0.05}
  gripper: {index: 6, convention: open_positive, threshold: 0.0}

furniture_bench_dataset_converted_externally_to_rlds:
  weight: 0.1
  included: true
  source: "FurnitureBench: 8-D action = delta EEF position (metres), delta orientation quaternion (x, y, z, w), gripper (-1 open, +1 close)"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  state_key: steps/observation/state
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 8
  translation: {index: [0, 1, 2], scale: 1.0}
  rotation: {index: [3, 4, 5, 6], encoding: quat_xyzw, scale: 1.0}
  gripper: {index: 7, convention: close_positive, threshold: 0.0}

# ------------------------------------------------------------------ excluded OXE datasets (units undocumented)
kuka:
  weight: 0.8341046294
  included: false
  exclude_reason: "QT-Opt commands: metric scale and frame of world_vector/rotation_delta are not documented in the OXE release"
  image_key: steps/observation/image
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta, steps/action/gripper_closedness_action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: relative, threshold: 0.5}

jaco_play:
  weight: 1.0
  included: false
  exclude_reason: "world_vector is a joystick command of undocumented scale; no rotation is recorded"
  image_key: steps/observation/image
  wrist_key: steps/observation/image_wrist
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/gripper_closedness_action]
  action_dim: 4
  translation: {index: [0, 1, 2], scale: null}
  rotation: {encoding: none}
  gripper: {index: 3, convention: relative, threshold: 0.5}

berkeley_cable_routing:
  weight: 1.0
  included: false
  exclude_reason: "world_vector/rotation_delta are velocity commands of undocumented scale; the gripper holds the cable throughout (no gripper action)"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist45_image
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta]
  action_dim: 6
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {convention: constant_closed}

roboturk:
  weight: 2.0
  included: false
  exclude_reason: "teleoperation deltas of undocumented scale"
  image_key: steps/observation/front_rgb
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta, steps/action/gripper_closedness_action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.5}

viola:
  weight: 2.0
  included: false
  exclude_reason: "normalised OSC commands (deoxys); the metric scale lives in the controller config, not in the data"
  image_key: steps/observation/agentview_rgb
  wrist_key: steps/observation/eye_in_hand_rgb
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta, steps/action/gripper_closedness_action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: axis_angle, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.5}

berkeley_autolab_ur5:
  weight: 2.0
  included: false
  exclude_reason: "units of world_vector/rotation_delta are not stated in the dataset description"
  image_key: steps/observation/image
  wrist_key: steps/observation/hand_image
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta, steps/action/gripper_closedness_action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: relative, threshold: 0.5}

toto:
  weight: 1.0
  included: false
  exclude_reason: "whether world_vector/rotation_delta are absolute poses or deltas is not documented"
  image_key: steps/observation/image
  language_key: steps/observation/natural_language_instruction
  action_keys: [steps/action/world_vector, steps/action/rotation_delta, steps/action/open_gripper]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: open_positive, threshold: 0.5}

language_table:
  weight: 0.1
  included: false
  exclude_reason: "2-D planar effector deltas in the board frame; no rotation or gripper; the board-to-robot frame is not documented"
  image_key: steps/observation/rgb
  language_key: steps/observation/instruction
  action_keys: [steps/action]
  action_dim: 2
  translation: {index: [0, 1], scale: null}
  rotation: {encoding: none}
  gripper: {convention: constant_open}

stanford_hydra_dataset_converted_externally_to_rlds:
  weight: 2.0
  included: false
  exclude_reason: "delta EEF action whose position/orientation units are not documented"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.5}

austin_buds_dataset_converted_externally_to_rlds:
  weight: 1.0
  included: false
  exclude_reason: "normalised OSC commands (deoxys); the metric scale lives in the controller config, not in the data"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: axis_angle, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.0}

nyu_franka_play_dataset_converted_externally_to_rlds:
  weight: 3.0
  included: false
  exclude_reason: "15-D action mixing joint and EEF terms; the EEF delta units are not documented"
  image_key: steps/observation/image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 15
  translation: {index: [7, 8, 9], scale: null}
  rotation: {index: [10, 11, 12], encoding: rpy, scale: null}
  gripper: {index: 13, convention: open_positive, threshold: 0.5}

ucsd_kitchen_dataset_converted_externally_to_rlds:
  weight: 2.0
  included: false
  exclude_reason: "actions are absolute end-effector targets of undocumented units, not per-step deltas"
  image_key: steps/observation/image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 8
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.5}

austin_sailor_dataset_converted_externally_to_rlds:
  weight: 1.0
  included: false
  exclude_reason: "normalised OSC commands (deoxys); the metric scale lives in the controller config, not in the data"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: axis_angle, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.0}

austin_sirius_dataset_converted_externally_to_rlds:
  weight: 1.0
  included: false
  exclude_reason: "normalised OSC commands (deoxys); the metric scale lives in the controller config, not in the data"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: axis_angle, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.0}

dlr_edan_shared_control_converted_externally_to_rlds:
  weight: 1.0
  included: false
  exclude_reason: "delta EEF action whose units are not documented"
  image_key: steps/observation/image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.5}

iamlab_cmu_pickup_insert_converted_externally_to_rlds:
  weight: 1.0
  included: false
  exclude_reason: "position + quaternion action: whether it is an absolute target pose or a delta is not documented"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 8
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5, 6], encoding: quat_xyzw, scale: null}
  gripper: {index: 7, convention: close_positive, threshold: 0.5}

utaustin_mutex:
  weight: 1.0
  included: false
  exclude_reason: "normalised OSC commands (deoxys); the metric scale lives in the controller config, not in the data"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: axis_angle, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.0}

berkeley_fanuc_manipulation:
  weight: 2.0
  included: false
  exclude_reason: "6-D delta EEF action of undocumented units; no gripper action (only gripper state)"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 6
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {key: steps/observation/state, index: 6, convention: close_positive, threshold: 0.5}

cmu_stretch:
  weight: 1.0
  included: false
  exclude_reason: "8-D action of a mobile manipulator; units and frame are not documented"
  image_key: steps/observation/image
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 8
  translation: {index: [0, 1, 2], scale: null}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: null}
  gripper: {index: 6, convention: close_positive, threshold: 0.5}

# ------------------------------------------------------------------ LIBERO (OpenVLA's re-rendered RLDS)
# The official human demonstrations, 256x256, no-op steps removed; actions are the robosuite
# OSC_POSE commands in [-1, 1] (+-1 = +-0.05 m, +-0.5 rad per step), gripper -1 open / +1 close.
libero_spatial_no_noops: &libero_osc
  weight: 1.0
  included: true
  source: "robosuite OSC_POSE: +-1 = +-0.05 m, +-0.5 rad (axis-angle) per step; gripper -1 open, +1 close"
  convert: osc_pose          # lada.actions.osc_to_canonical (the fields below say the same thing)
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  state_key: steps/observation/state
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: 0.05}
  rotation: {index: [3, 4, 5], encoding: axis_angle, scale: 0.5}
  gripper: {index: 6, convention: close_positive, threshold: 0.0}
libero_object_no_noops: *libero_osc
libero_goal_no_noops: *libero_osc
libero_10_no_noops: *libero_osc

# ------------------------------------------------------------------ our simulated demonstrations
# Written by lada.data.rlds.RldsWriter from the scripted experts (same OSC_POSE convention).
libero_sim: *libero_osc
mimicgen_sim: *libero_osc

# ------------------------------------------------------------------ user datasets
# A dataset converted with the public RLDS dataset-builder template: 7-D action already in
# metres/radians per step (roll/pitch/yaw deltas), gripper -1 open / +1 close.
rlds_template:
  weight: 1.0
  included: true
  source: "RLDS dataset-builder template: metres/radians per step, gripper -1 open, +1 close"
  image_key: steps/observation/image
  wrist_key: steps/observation/wrist_image
  state_key: steps/observation/state
  language_key: steps/language_instruction
  action_keys: [steps/action]
  action_dim: 7
  translation: {index: [0, 1, 2], scale: 1.0}
  rotation: {index: [3, 4, 5], encoding: rpy, scale: 1.0}
  gripper: {index: 6, convention: close_positive, threshold: 0.0}
