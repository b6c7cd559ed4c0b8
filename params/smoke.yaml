# The SMOKE profile: the whole DAG on the least data that runs it (two demonstrations a task, 20
# training steps, one 24-step episode a table cell). It checks the plumbing end to end
# (`bash scripts/smoke_repro.sh`); its numbers carry no signal and its tables say so.
# Used like the paper profile: `cp params/smoke.yaml params.yaml` in a scratch copy, then `dvc repro`.
# Held-out fractions of 0.3: the split hashes episode ids, and at two demonstrations a task 0.3
# keeps one episode on each side of every single-source fine-tune (blake2b of the ids, computed).
profile: smoke (tiny)
seed: 0
primitives:
  translation_scheme: axes6
  translation_deadzone: 0.001
  translation_edges:
  - 0.003
  - 0.007
  - 0.013
  - 0.027
  - 0.05
  rotation_scheme: axes6
  rotation_deadzone: 1.0
  rotation_edges:
  - 3.0
  - 7.0
  - 12.0
  - 20.0
  - 30.0
  grid_ratio: 0.5
  gripper_threshold: 0.5
model:
  clip_model: lada-tiny-rn
  pretrained: null
  hidden_dim: 512
  chunk: 8
  freeze: none
render:
  reflections: false
  multisample: false
  meshes: fast
  image_size:
    libero: 128
    mimicgen: 84
demos:
  workers: 2
  frame_stride: 1
  image_encoding: jpeg
  corpora:
    libero_spatial:
      tasks: '2'
      per_task: 2
    libero_object:
      tasks: '0'
      per_task: 2
    libero_goal:
      tasks: 1,2,5
      per_task: 2
    libero_10:
      tasks: '5'
      per_task: 2
    libero_90:
      tasks: '0'
      per_task: 2
    Stack_D0:
      tasks: '0'
      per_task: 2
    StackThree_D0:
      tasks: '0'
      per_task: 2
    Threading_D0:
      tasks: '0'
      per_task: 2
datasets:
  libero_spatial:
    source: data/demos/libero_spatial/libero_spatial/1.0.0
    entry: libero_sim
  libero_object:
    source: data/demos/libero_object/libero_object/1.0.0
    entry: libero_sim
  libero_goal:
    source: data/demos/libero_goal/libero_goal/1.0.0
    entry: libero_sim
  libero_10:
    source: data/demos/libero_10/libero_10/1.0.0
    entry: libero_sim
  libero_90:
    source: data/demos/libero_90/libero_90/1.0.0
    entry: libero_sim
  Stack_D0:
    source: data/demos/Stack_D0/Stack_D0/1.0.0
    entry: mimicgen_sim
  StackThree_D0:
    source: data/demos/StackThree_D0/StackThree_D0/1.0.0
    entry: mimicgen_sim
  Threading_D0:
    source: data/demos/Threading_D0/Threading_D0/1.0.0
    entry: mimicgen_sim
ingest:
  image_size: null
  jpeg_quality: 95
  rows_per_group: 512
  rows_per_part: 65536
  max_episodes: null
  zstd_level: 3
pretrain:
  sources:
    libero_90: data/labelled/libero_90
    Stack_D0: data/labelled/Stack_D0
    StackThree_D0: data/labelled/StackThree_D0
    Threading_D0: data/labelled/Threading_D0
  heldout_fraction: 0.3
  threads: 2
  batch_size: 32
  steps: 20
  temperature: 0.07
  lam: 1.0
  soft_weights:
  - 4.0
  - 2.0
  - 1.0
  eval_every: 10
  eval_batches: 2
  checkpoint_every: 10
  optim:
    lr: 0.001
    warmup_steps: 2
finetune:
  heldout_fraction: 0.3
  threads: 2
  batch_size: 32
  steps: 20
  eval_every: 10
  eval_batches: 2
  checkpoint_every: 10
  optim:
    lr: 0.001
    warmup_steps: 2
  freeze: none
  augment:
    enabled: false
  normalization: mean_std
  benchmarks:
    libero:
      chunk: 8
      steps: 20
      sources:
        libero_spatial: data/labelled/libero_spatial
        libero_object: data/labelled/libero_object
        libero_goal: data/labelled/libero_goal
        libero_10: data/labelled/libero_10
      task_ratio:
        push the plate to the front of the stove: 0.0
        put the wine bottle on top of the cabinet: 0.0
    mimicgen:
      chunk: 4
      steps: 20
      sources:
        Stack_D0: data/labelled/Stack_D0
        StackThree_D0: data/labelled/StackThree_D0
        Threading_D0: data/labelled/Threading_D0
    goal_r0:
      chunk: 8
      steps: 10
      sources:
        libero_goal: data/labelled/libero_goal
      task_ratio:
        push the plate to the front of the stove: 0.0
        put the wine bottle on top of the cabinet: 0.0
    goal_r20:
      chunk: 8
      steps: 10
      sources:
        libero_goal: data/labelled/libero_goal
      task_ratio:
        push the plate to the front of the stove: 0.2
        put the wine bottle on top of the cabinet: 0.2
    goal_r50:
      chunk: 8
      steps: 10
      sources:
        libero_goal: data/labelled/libero_goal
      task_ratio:
        push the plate to the front of the stove: 0.5
        put the wine bottle on top of the cabinet: 0.5
    goal_r100:
      chunk: 8
      steps: 10
      sources:
        libero_goal: data/labelled/libero_goal
      task_ratio:
        push the plate to the front of the stove: 1.0
        put the wine bottle on top of the cabinet: 1.0
    single_Stack:
      chunk: 4
      steps: 10
      heldout_fraction: 0.3
      sources:
        Stack_D0: data/labelled/Stack_D0
    single_StackThree:
      chunk: 4
      steps: 10
      heldout_fraction: 0.3
      sources:
        StackThree_D0: data/labelled/StackThree_D0
    single_Threading:
      chunk: 4
      steps: 10
      heldout_fraction: 0.3
      sources:
        Threading_D0: data/labelled/Threading_D0
eval:
  libero:
    suites:
    - libero_spatial
    - libero_object
    - libero_goal
    - libero_10
    tasks:
      libero_spatial:
      - 2
      libero_object:
      - 0
      libero_goal:
      - 1
      libero_10:
      - 5
    trials: 1
    workers: 2
    envs_per_worker: 2
    videos_per_task: 1
    protocol:
      max_steps: 24
  mimicgen:
    suites:
    - Stack_D0
    - StackThree_D0
    - Threading_D0
    trials: 1
    workers: 2
    envs_per_worker: 2
    videos_per_task: 0
    protocol:
      max_steps: 24
generalization:
  suite: libero_goal
  cross_task:
  - push the plate to the front of the stove
  similar_task:
  - put the wine bottle on top of the cabinet
  ratios:
  - 0
  - 100
  trials: 1
embeddings:
  datasets:
  - libero_90
  - Stack_D0
  - StackThree_D0
  - Threading_D0
multitask:
  tasks:
    Stack: Stack_D0
    StackThree: StackThree_D0
    Threading: Threading_D0
variants:
- lada
- no_scl
- no_aw
- clip_rt
benchmarks:
- libero
- mimicgen
mimicgen_variants:
- lada
- clip_rt
finetune_runs:
  lada-libero:
    variant: lada
    benchmark: libero
  no_scl-libero:
    variant: no_scl
    benchmark: libero
  no_aw-libero:
    variant: no_aw
    benchmark: libero
  clip_rt-libero:
    variant: clip_rt
    benchmark: libero
  lada-mimicgen:
    variant: lada
    benchmark: mimicgen
  clip_rt-mimicgen:
    variant: clip_rt
    benchmark: mimicgen
study_variants:
- lada
- clip_rt
