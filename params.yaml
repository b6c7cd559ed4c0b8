# Every knob of the study. This file is the DEFAULT profile: a laptop/CI-sized run on a 2-core CPU
# with no network (tiny CLIP, scripted-expert demonstrations, few rollouts). Its numbers are
# small-scale and labelled so. Paper scale: see params/paper.yaml and the README.
profile: default (small-scale)
seed: 0

# ---- the method ----------------------------------------------------------------------------------
primitives:                      # Π (lada.primitives.PrimitiveSpec)
  translation_scheme: axes6      # axes6 | grid26
  translation_deadzone: 0.001    # m/step below which: "no translation"
  translation_edges: [0.003, 0.007, 0.013, 0.027, 0.05]
  rotation_scheme: axes6
  rotation_deadzone: 1.0         # deg/step below which: "no rotation"
  rotation_edges: [3.0, 7.0, 12.0, 20.0, 30.0]
  grid_ratio: 0.5
  gripper_threshold: 0.5

model:                           # lada.model.ModelConfig
  clip_model: lada-effnet-minilm # paper: ViT-L-14. Pretrained towers from registry wheels (lada/towers.py):
                                 # ImageNet EfficientNet-Lite0 at 128 px, the all-MiniLM-L6-v2 sentence
                                 # encoder; lada-tiny-rn (a random-init 64-px CLIP ResNet) is the old default
  pretrained: wheels             # the towers' shipped weights; null = random init; paper: a local checkpoint
  hidden_dim: 512
  chunk: 8                       # overridden per benchmark (LIBERO 8, MimicGen 4)
  freeze: towers                 # both pretrained trunks frozen, their projections trained: training reads
                                 # the trunk's features from data/features (`lada features`)
  image_pool: spatial            # the trunk's 4x4 map through a trainable projection (lada.model.
                                 # SpatialProjection) instead of its global average: which bowl, where
  inputs: [image]                # observations the policy reads besides the instruction: image (the
                                 # agentview frame, required), wrist_image (the wrist camera: needs
                                 # `lada demos --wrist` frames), state (8-D eef pos, axis-angle, finger
                                 # qpos); extra inputs are added to the image feature from zero-initialised
                                 # heads and trained in fine-tuning only (lada.model.LadaModel.embed_obs)
  state_dim: 8                   # length of the recorded robot state (lada.sim.scene_env.robot_state)

# ---- rendering: one set of options for demonstrations and evaluation (training frames = eval frames)
render:                          # lada.sim.render.RenderConfig; paper: both true (robosuite's defaults)
  reflections: false             # LIBERO-Goal 128² frame: 171 ms with both on, 108 ms reflections off,
  multisample: false             # 61 ms both off (python benchmarks/render.py)
  meshes: fast                   # decimated visual meshes (lada.sim.meshes; physics bit-identical):
                                 # 31 vs 124 ms a frame, 3.99x, SSIM 0.961 on 56 states (benchmarks/render.py)
  image_size: {libero: 128, mimicgen: 84}   # px, square agentview frames of a benchmark's demonstrations
                                 # and its evaluation alike (paper: LIBERO 256, MimicGen 84 as Phoenix)

# ---- data ------------------------------------------------------------------------------------------
demos:                           # `lada demos` per corpus: scripted experts, recorded then rendered
  workers: 1                     # one process a stage: `lada repro` runs two stages side by side on the
                                 # 2-core machine, one core each (pipeline/scheduler.py)
  frame_stride: 1
  image_encoding: jpeg
  corpora:                       # suite -> tasks and demonstration attempts per task
    # Table 1: three tasks per LIBERO suite in one model, so the instruction decides (libero_goal's
    # share one scene; libero_spatial's differ only in which black bowl). All six scored 1.00 for the
    # experts on the 50 official init states (docs/experts.md). With the random-init tiny towers
    # this failed (few demonstrations of many tasks: every rollout failed); issue 38 gives it the
    # pretrained, frozen towers. Both cameras: Table 1's LaDA with the wrist view 56/84 against
    # 40/84 on the same pretraining, recordings and episodes (docs/measurements.md, issue 38)
    libero_spatial: {tasks: "0,2,3", per_task: 20, views: "image,wrist_image"} # bowl between plate and ramekin / table centre / on the cookie box
    libero_object: {tasks: "0,1,2", per_task: 20, views: "image,wrist_image"} # alphabet soup / cream cheese / salad dressing into the basket
    libero_goal: {tasks: "1,2,4,5,9", per_task: 20, views: "image,wrist_image"} # 1, 4, 9: Table 1 (bowl on the stove, bowl on top of the
                                                     # cabinet, wine bottle on the rack); 2 and 5: the
                                                     # generalization study's held-out instructions
    libero_10: {tasks: "0,2,5", per_task: 20, views: "image,wrist_image"} # soup + sauce into the basket / stove + moka pot / book into the caddy
    libero_90: {tasks: "0-2", per_task: 2, views: image}         # pretraining corpus (with MimicGen)
    Coffee_D0: {tasks: "0", per_task: 2, views: "image,wrist_image"}
    Coffee_D1: {tasks: "0", per_task: 2, views: "image,wrist_image"}
    Stack_D0: {tasks: "0", per_task: 50, views: "image,wrist_image"}  # MimicGen's shortest task (108 expert
                                                   # steps); 50 demos, 6000 steps: 2/20, 150: 0/20 (docs/measurements.md)
    Stack_D1: {tasks: "0", per_task: 2, views: "image,wrist_image"}
    StackThree_D0: {tasks: "0", per_task: 4, views: "image,wrist_image"}
    StackThree_D1: {tasks: "0", per_task: 4, views: "image,wrist_image"}
    Threading_D0: {tasks: "0", per_task: 4, views: "image,wrist_image"}
    ThreePieceAssembly_D0: {tasks: "0", per_task: 2, views: "image,wrist_image"}
    ThreePieceAssembly_D1: {tasks: "0", per_task: 2, views: "image,wrist_image"}

datasets:                        # `lada ingest` per dataset: a TFDS/RLDS version dir + its registry entry
  libero_spatial: {source: data/demos/libero_spatial/libero_spatial/1.0.0, entry: libero_sim}
  libero_object: {source: data/demos/libero_object/libero_object/1.0.0, entry: libero_sim}
  libero_goal: {source: data/demos/libero_goal/libero_goal/1.0.0, entry: libero_sim}
  libero_10: {source: data/demos/libero_10/libero_10/1.0.0, entry: libero_sim}
  libero_90: {source: data/demos/libero_90/libero_90/1.0.0, entry: libero_sim}
  Coffee_D0: {source: data/demos/Coffee_D0/Coffee_D0/1.0.0, entry: mimicgen_sim}
  Coffee_D1: {source: data/demos/Coffee_D1/Coffee_D1/1.0.0, entry: mimicgen_sim}
  Stack_D0: {source: data/demos/Stack_D0/Stack_D0/1.0.0, entry: mimicgen_sim}
  Stack_D1: {source: data/demos/Stack_D1/Stack_D1/1.0.0, entry: mimicgen_sim}
  StackThree_D0: {source: data/demos/StackThree_D0/StackThree_D0/1.0.0, entry: mimicgen_sim}
  StackThree_D1: {source: data/demos/StackThree_D1/StackThree_D1/1.0.0, entry: mimicgen_sim}
  Threading_D0: {source: data/demos/Threading_D0/Threading_D0/1.0.0, entry: mimicgen_sim}
  ThreePieceAssembly_D0: {source: data/demos/ThreePieceAssembly_D0/ThreePieceAssembly_D0/1.0.0, entry: mimicgen_sim}
  ThreePieceAssembly_D1: {source: data/demos/ThreePieceAssembly_D1/ThreePieceAssembly_D1/1.0.0, entry: mimicgen_sim}

ingest:                          # `lada ingest` (lada.data.ingest.IngestConfig)
  image_size: null               # null keeps the source frames' size and bytes
  jpeg_quality: 95
  rows_per_group: 512
  rows_per_part: 65536
  max_episodes: null
  zstd_level: 3

# ---- training --------------------------------------------------------------------------------------
pretrain:                        # lada.train.PretrainConfig; corpus = libero_90 + MimicGen demos
  sources:
    libero_90: data/labelled/libero_90
    Coffee_D0: data/labelled/Coffee_D0
    Coffee_D1: data/labelled/Coffee_D1
    Stack_D0: data/labelled/Stack_D0
    Stack_D1: data/labelled/Stack_D1
    StackThree_D0: data/labelled/StackThree_D0
    StackThree_D1: data/labelled/StackThree_D1
    Threading_D0: data/labelled/Threading_D0
    ThreePieceAssembly_D0: data/labelled/ThreePieceAssembly_D0
    ThreePieceAssembly_D1: data/labelled/ThreePieceAssembly_D1
  heldout_fraction: 0.15
  threads: 1                     # as finetune.threads
  batch_size: 32
  steps: 2000                    # on cached features a step is ~20 ms (benchmarks/train.py --cache); the
                                 # random-init tiny towers' 600 steps (rotation 2.21-3.01x chance over seeds
                                 # 0-3, docs/measurements.md) were bound by the image tower's cost
  temperature: 0.07
  lam: 1.0
  soft_weights: [4.0, 2.0, 1.0]   # (w_t, w_r, w_g) of S: a shared primitive counts by its information -ln P(match), ~4:2:1 here (docs/contrastive.md)
  feature_root: data/features    # the image trunk's cached features (dvc stage features@<dataset>)
  augment: {enabled: false}      # cached features are of the unaugmented frames (lada.data.features)
  eval_every: 500
  eval_batches: 40               # 1280 frames: the whole held-out split (1259 frames of the default
                                 # data; 32 batches read 1024 of them)
  checkpoint_every: 500
  optim: {lr: 0.001, warmup_steps: 20}

finetune:                        # lada.train.FinetuneConfig, one entry per fine-tuning benchmark
  heldout_fraction: 0.1          # episodes held out (by a hash of the episode id) for the L1 diagnostics
  threads: 1                     # torch/BLAS threads: 2 threads ran only 1.39-1.42x the samples/s of 1 on
                                 # the 2-core machine (python benchmarks/train.py --threads 1,2), so
                                 # `lada repro` runs two one-thread stages at once, one core each
  batch_size: 32
  steps: 600                     # default for benchmarks that set none
  eval_every: 500
  eval_batches: 32               # held-out frames read: up to 32 x batch_size
  checkpoint_every: 500
  optim: {lr: 0.001, warmup_steps: 20}
  freeze: towers                 # model.freeze for fine-tuning only (the paper fine-tunes everything)
  inputs: [image, state]         # model.inputs for fine-tuning only (pretraining reads (V_t, L_t)): the
                                 # 8-D robot state too. Table 1's LaDA with it 41/84 against 25/84 on the
                                 # same pretraining and episodes, paired +19.0 pp [+6.7, +30.5] (docs/
                                 # measurements.md); LIBERO's and MimicGen's benchmarks add the wrist
                                 # camera. CLIP-RT* reads what LaDA reads (CLIP-RT as published: one
                                 # agentview frame), so Table 1 compares the methods on one input set
  feature_root: data/features
  augment: {enabled: false}      # OpenVLA's augmentation (paper profile); off at this data scale
  normalization: mean_std        # action targets (a - mean) / std: no clamp, so every recorded action
                                 # survives the round trip (q01_q99, OpenVLA's, clips the 2 % extremes:
                                 # a replayed Stack_D0 expert then failed 2 of 10)
  benchmarks:
    libero:                      # multi-task over Table 1's twelve LIBERO tasks (three a suite)
      chunk: 8
      inputs: &libero_inputs [image, wrist_image, state]   # OpenVLA-OFT's LIBERO inputs: with the wrist
                                 # camera 56/84 against 40/84 without, paired +19.0 pp [+8.2, +29.1]
      steps: 8000                # twelve tasks in one model, on cached features (~20 ms a step). The tiny
      sources: &table1_sources   # towers' four-task model took 5000 steps end to end (58/80 and 55/80 over
                                 # seeds 0 and 1; docs/measurements.md)
        libero_spatial: data/labelled/libero_spatial
        libero_object: data/labelled/libero_object
        libero_goal: data/labelled/libero_goal
        libero_10: data/labelled/libero_10
      # libero_goal's tasks share one scene: the generalization study's two held-out instructions
      # stay out of Table 1's model (1500 steps with them: the goal task 0/20; 3000 without: 14/20)
      task_ratio:
        "push the plate to the front of the stove": 0.0
        "put the wine bottle on top of the cabinet": 0.0
    mimicgen:                    # multi-task over the nine MimicGen variants
      chunk: 4
      inputs: [image, wrist_image, state]   # Phoenix's protocol: both cameras and the robot state
      steps: 8000                # nine variants in one model, on cached features (~10 ms a step). 800
                                 # steps: Stack_D0 0/20, held-out L1 ratio 0.47; 8000: 3/20 on the same
                                 # 20 episodes, 0.37 (docs/measurements.md, issue 40)
      sources:
        Coffee_D0: data/labelled/Coffee_D0
        Coffee_D1: data/labelled/Coffee_D1
        Stack_D0: data/labelled/Stack_D0
        Stack_D1: data/labelled/Stack_D1
        StackThree_D0: data/labelled/StackThree_D0
        StackThree_D1: data/labelled/StackThree_D1
        Threading_D0: data/labelled/Threading_D0
        ThreePieceAssembly_D0: data/labelled/ThreePieceAssembly_D0
        ThreePieceAssembly_D1: data/labelled/ThreePieceAssembly_D1
    # generalization study (paper §4.3), read as written: the held-out instructions (generalization.
    # cross_task, .similar_task) are never trained on, and the training-data ratio r scales the
    # episodes of LIBERO-Goal's training tasks (1, 4, 9: the similar-task instruction's relatives
    # "put the bowl on top of the cabinet" and "put the wine bottle on the rack", and "put the bowl on
    # the stove") inside Table 1's recipe: its four suites' sources, its 8000 steps. r100 is Table 1's
    # own model (benchmark libero); goal_counterpart trains the held-out instructions' own demonstrations
    # in too: the bar that says whether a policy can do the task at all
    goal_r0:
      chunk: 8
      inputs: *libero_inputs     # Table 1's recipe
      steps: 8000
      sources: *table1_sources
      source_ratio: {libero_goal: 0.0}   # libero_goal's other instructions (its training tasks) at r
      task_ratio:
        "push the plate to the front of the stove": 0.0
        "put the wine bottle on top of the cabinet": 0.0
    goal_r20:
      chunk: 8
      inputs: *libero_inputs     # Table 1's recipe
      steps: 8000
      sources: *table1_sources
      source_ratio: {libero_goal: 0.2}   # libero_goal's other instructions (its training tasks) at r
      task_ratio:
        "push the plate to the front of the stove": 0.0
        "put the wine bottle on top of the cabinet": 0.0
    goal_r50:
      chunk: 8
      inputs: *libero_inputs     # Table 1's recipe
      steps: 8000
      sources: *table1_sources
      source_ratio: {libero_goal: 0.5}   # libero_goal's other instructions (its training tasks) at r
      task_ratio:
        "push the plate to the front of the stove": 0.0
        "put the wine bottle on top of the cabinet": 0.0
    goal_counterpart:            # Table 1's recipe with the held-out instructions' demonstrations in
      chunk: 8
      inputs: *libero_inputs
      steps: 8000
      sources: *table1_sources
    # multi-task study: single-task fine-tunes (the multi-task model is `mimicgen` above)
    single_Stack: {chunk: 4, inputs: [image, wrist_image, state], steps: 6000, heldout_fraction: 0.1,
                   sources: {Stack_D0: data/labelled/Stack_D0}}   # 2000 steps: 0/6, 6000: 2/20 (issue 40)
    twin:                        # the real-robot twin (params twin), from LaDA's pretraining as the paper's robot
      chunk: 4
      steps: 1500
      sources: {CubeInBox: data/labelled/CubeInBox}
    single_StackThree: {chunk: 4, inputs: [image, wrist_image, state], steps: 100, heldout_fraction: 0.25, sources: {StackThree_D0: data/labelled/StackThree_D0}}
    single_Threading: {chunk: 4, inputs: [image, wrist_image, state], steps: 100, heldout_fraction: 0.25, sources: {Threading_D0: data/labelled/Threading_D0}}

# ---- evaluation (protocols of DESIGN.md; fewer tasks and trials in this profile) ------------------
eval:                            # protocols of DESIGN.md; fewer tasks and trials in this profile
  libero:
    suites: [libero_spatial, libero_object, libero_goal, libero_10]
    tasks: {libero_spatial: [0, 2, 3], libero_object: [0, 1, 2], libero_goal: [1, 4, 9], libero_10: [0, 2, 5]}  # paper: all 10
    trials: 7                    # official init states per task (paper: 50): 21 episodes a suite column, every variant the same
    workers: 1                   # one process a stage, its core's (`lada repro` runs two stages at once)
    envs_per_worker: 1           # one env a worker: 4 envs with batched queries ran 1.00-1.06x the episodes/s
                                 # (the tiny policy is ~7 % of a rollout: bound 1.06x) and, with a trained
                                 # model, other steps in 8 of 16 episodes (batched rows differ in float
                                 # rounding; python benchmarks/rollout.py --only batched [--checkpoint])
    envs_per_worker_by_variant: {clip_rt: 4}   # CLIP-RT* is queried (and renders) every step: 4 envs
                                 # 1.10x the episodes/s (bound 1.17x), the same outcomes in 16 of 16
    videos_per_task: 1
  mimicgen:
    suites: [Stack_D0, StackThree_D0, Threading_D0]   # the multi-task study's three (paper: all nine)
    trials: 20                   # saved init states per variant: 20 episodes a cell, 60 a model (paper: 50)
    workers: 1
    envs_per_worker: 1           # as eval.libero
    envs_per_worker_by_variant: {clip_rt: 4}
    videos_per_task: 0

generalization:                  # LIBERO-Goal (paper §4.3); the held-out instruction lists are frozen here
  suite: libero_goal
  cross_task: ["push the plate to the front of the stove"]
  similar_task: ["put the wine bottle on top of the cabinet"]
  # "ratio", read as written: the held-out instructions are never trained on, and r % of the other
  # LIBERO-Goal tasks' training episodes are kept (finetune.benchmarks.goal_r<r>), in Table 1's recipe
  reading: held-out instructions never trained; ratio = share of the other LIBERO-Goal tasks' episodes kept
  ratios: [0, 20, 50, 100]       # the paper's four, each its own fine-tune at Table 1's budget
  models: {r0: goal_r0, r20: goal_r20, r50: goal_r50, r100: libero, control: goal_counterpart}
                                 # bar -> the fine-tune (models/finetune/<variant>-<benchmark>) it rolls
                                 # out; r100 is Table 1's model itself (its held-out instructions at 0)
  trials: 20                     # init states per held-out instruction: 20 episodes a bar

robustness:                      # eval_robustness@<variant> (docs/robustness.md): Table 1's model on
  trials: 2                      # Table 1's tasks (eval.libero.tasks), init states 0-1 of each: 12 x 2 = 24
                                 # episodes a cell, paired with the same episodes of eval_libero@<variant>
  families:                      # name -> {pro: LIBERO-PRO perturbation} | {perturb: "family:magnitude"}
    swap: {pro: swap}            # object positions swapped (the paper's real-robot "object pose, box placement")
    light: {perturb: "light:0.5"}   # every light scaled by a factor in [0.5, 1.5] (its "lighting")

twin:                            # eval_twin@<variant> (docs/robustness.md): the paper's real-robot task
  suite: CubeInBox               # (§4.4: cube into a box, one static camera) simulated; Table R2.
                                 # Not in this profile's DAG (twin_variants: []): its chain took ~1000
                                 # stage seconds, which issue 19's 90-minute ceiling cannot spare.
                                 # `lada repro --profile twin` (params/twin.yaml) adds it; the paper runs it
  trials: 20                     # init states 0-19: 20 episodes a cell, each family paired by init index
  protocol: {max_steps: 300}     # its demonstrations' horizon (the expert needs 100-151 steps); MimicGen's 500
  families:                      # the paper's four variations, with MimicGen's protocol otherwise
    object_pose: {suite: CubeInBox_pose}      # the cube anywhere on the table's near half
    box_placement: {suite: CubeInBox_box}     # the box moved by up to 12 cm and turned by up to 45 deg
    lighting: {perturb: "light:0.5"}          # every light scaled by a factor in [0.5, 1.5]
    object_color: {perturb: "object_color:0.8"}   # the cube's colour blended 80 % towards a random one

embeddings:                      # the t-SNE figure: held-out frames of these pretraining datasets
  datasets: [libero_90, Stack_D0, StackThree_D0, Threading_D0, Coffee_D0]

multitask:                       # MimicGen single- vs multi-task (paper's multi-task figure)
  tasks: {Stack: Stack_D0, StackThree: StackThree_D0, Threading: Threading_D0}

# ---- the sweep ---------------------------------------------------------------------------------------
variants: [lada, no_scl, no_aw, clip_rt]   # Table 1 and the ablation Table 3's rows
runs: [lada, no_scl, no_aw, clip_rt,       # pretrain@<run> -> finetune@<run>-libero -> eval_libero@<run>:
       lada-s1, no_scl-s1, no_aw-s1, clip_rt-s1,   # each Table 1 variant under three seeds, on the same
       lada-s2, no_scl-s2, no_aw-s2, clip_rt-s2]   # demonstrations and episodes. <variant> trains with the
                                 # top-level seed, <variant>-s<k> with seed k (lada.variants.parse_run);
                                 # Tables 1 and 3 pool a variant's seeds (lada/report_seeds.py). The
                                 # other studies use the <variant> runs
benchmarks: [libero, mimicgen]
mimicgen_variants: [lada, no_scl, clip_rt]  # eval_mimicgen@<v>: Table 2's measured rows (paper.yaml: all four)
finetune_runs:                   # finetune@<variant>-<benchmark>: every variant on LIBERO, mimicgen_variants
  lada-libero: {variant: lada, benchmark: libero}           # on MimicGen (tests/test_flows.py
  no_scl-libero: {variant: no_scl, benchmark: libero}       # checks the three lists agree)
  no_aw-libero: {variant: no_aw, benchmark: libero}
  clip_rt-libero: {variant: clip_rt, benchmark: libero}
  lada-s1-libero: {variant: lada-s1, benchmark: libero}     # the seed replicas of params runs
  no_scl-s1-libero: {variant: no_scl-s1, benchmark: libero}
  no_aw-s1-libero: {variant: no_aw-s1, benchmark: libero}
  clip_rt-s1-libero: {variant: clip_rt-s1, benchmark: libero}
  lada-s2-libero: {variant: lada-s2, benchmark: libero}
  no_scl-s2-libero: {variant: no_scl-s2, benchmark: libero}
  no_aw-s2-libero: {variant: no_aw-s2, benchmark: libero}
  clip_rt-s2-libero: {variant: clip_rt-s2, benchmark: libero}
  lada-mimicgen: {variant: lada, benchmark: mimicgen}
  no_scl-mimicgen: {variant: no_scl, benchmark: mimicgen}
  clip_rt-mimicgen: {variant: clip_rt, benchmark: mimicgen}
  lada-goal_r0: {variant: lada, benchmark: goal_r0}         # the generalization study's fine-tunes: every
  lada-goal_r20: {variant: lada, benchmark: goal_r20}       # study_variants entry, each bar of
  lada-goal_r50: {variant: lada, benchmark: goal_r50}       # generalization.models but Table 1's own
  lada-goal_counterpart: {variant: lada, benchmark: goal_counterpart}
  clip_rt-goal_r0: {variant: clip_rt, benchmark: goal_r0}
  clip_rt-goal_r20: {variant: clip_rt, benchmark: goal_r20}
  clip_rt-goal_r50: {variant: clip_rt, benchmark: goal_r50}
  clip_rt-goal_counterpart: {variant: clip_rt, benchmark: goal_counterpart}
study_variants: [lada, clip_rt]  # compared in the generalization and multi-task studies
twin_variants: []                # eval_twin@<v>: none here (see twin above); params/twin.yaml and the
                                 # paper profile: [lada], as the paper's robot ran LaDA alone
