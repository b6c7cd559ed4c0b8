# Paper scale. Switch with one command:   cp params/paper.yaml params.yaml && dvc repro
# (back to the default: git checkout params.yaml). Needs: a local OpenCLIP ViT-L-14 checkpoint at
# model.pretrained, Open X-Embodiment and OpenVLA's libero_*_no_noops RLDS under /data/oxe (edit
# `datasets`), GPUs (training stages run under torchrun: see the README).
# The four OXE datasets listed are those whose action conventions the registry converts without
# guessing (lada/data/oxe_registry.yaml says why the others are excluded); weights are OpenVLA's.
profile: paper (ViT-L/14, OXE, 50 trials)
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
  clip_model: ViT-L-14
  pretrained: checkpoints/open_clip_ViT-L-14-openai.pt
  hidden_dim: 512
  chunk: 8
  freeze: none
render:
  reflections: true
  multisample: true
  meshes: full
  image_size: {libero: 256, mimicgen: 84}
demos:
  workers: 16
  frame_stride: 1
  image_encoding: jpeg
  corpora:
    Coffee_D0:
      tasks: '0'
      per_task: 1000
    Coffee_D1:
      tasks: '0'
      per_task: 1000
    Stack_D0:
      tasks: '0'
      per_task: 1000
    Stack_D1:
      tasks: '0'
      per_task: 1000
    StackThree_D0:
      tasks: '0'
      per_task: 1000
    StackThree_D1:
      tasks: '0'
      per_task: 1000
    Threading_D0:
      tasks: '0'
      per_task: 1000
    ThreePieceAssembly_D0:
      tasks: '0'
      per_task: 1000
    ThreePieceAssembly_D1:
      tasks: '0'
      per_task: 1000
datasets:
  fractal20220817_data:
    source: /data/oxe/fractal20220817_data/0.1.0
    entry: fractal20220817_data
  bridge_orig:
    source: /data/oxe/bridge_orig/1.0.0
    entry: bridge_orig
  taco_play:
    source: /data/oxe/taco_play/0.1.0
    entry: taco_play
  furniture_bench:
    source: /data/oxe/furniture_bench_dataset_converted_externally_to_rlds/0.1.0
    entry: furniture_bench_dataset_converted_externally_to_rlds
  libero_spatial_no_noops:
    source: /data/oxe/libero_spatial_no_noops/1.0.0
    entry: libero_spatial_no_noops
  libero_object_no_noops:
    source: /data/oxe/libero_object_no_noops/1.0.0
    entry: libero_object_no_noops
  libero_goal_no_noops:
    source: /data/oxe/libero_goal_no_noops/1.0.0
    entry: libero_goal_no_noops
  libero_10_no_noops:
    source: /data/oxe/libero_10_no_noops/1.0.0
    entry: libero_10_no_noops
  Coffee_D0:
    source: data/demos/Coffee_D0/Coffee_D0/1.0.0
    entry: mimicgen_sim
  Coffee_D1:
    source: data/demos/Coffee_D1/Coffee_D1/1.0.0
    entry: mimicgen_sim
  Stack_D0:
    source: data/demos/Stack_D0/Stack_D0/1.0.0
    entry: mimicgen_sim
  Stack_D1:
    source: data/demos/Stack_D1/Stack_D1/1.0.0
    entry: mimicgen_sim
  StackThree_D0:
    source: data/demos/StackThree_D0/StackThree_D0/1.0.0
    entry: mimicgen_sim
  StackThree_D1:
    source: data/demos/StackThree_D1/StackThree_D1/1.0.0
    entry: mimicgen_sim
  Threading_D0:
    source: data/demos/Threading_D0/Threading_D0/1.0.0
    entry: mimicgen_sim
  ThreePieceAssembly_D0:
    source: data/demos/ThreePieceAssembly_D0/ThreePieceAssembly_D0/1.0.0
    entry: mimicgen_sim
  ThreePieceAssembly_D1:
    source: data/demos/ThreePieceAssembly_D1/ThreePieceAssembly_D1/1.0.0
    entry: mimicgen_sim
ingest:
  image_size: 224
  jpeg_quality: 95
  rows_per_group: 512
  rows_per_part: 65536
  max_episodes: null
  zstd_level: 3
pretrain:
  sources:
    fractal20220817_data: data/labelled/fractal20220817_data
    bridge_orig: data/labelled/bridge_orig
    taco_play: data/labelled/taco_play
    furniture_bench: data/labelled/furniture_bench
  heldout_fraction: 0.01
  batch_size: 1024
  steps: 100000
  temperature: 0.07
  lam: 1.0
  eval_every: 2000
  eval_batches: 16
  checkpoint_every: 2000
  optim:
    lr: 0.0001
    warmup_steps: 2000
  source_weights:
    fractal20220817_data: 0.54087122203
    bridge_orig: 1.0
    taco_play: 2.0
    furniture_bench: 0.1
finetune:
  heldout_fraction: 0.05
  batch_size: 256
  steps: 30000
  eval_every: 2000
  eval_batches: 4
  checkpoint_every: 2000
  optim:
    lr: 0.0001
    warmup_steps: 1000
  freeze: none
  normalization: q01_q99
  augment:
    enabled: true
  benchmarks:
    libero:
      chunk: 8
      sources:
        libero_spatial_no_noops: data/labelled/libero_spatial_no_noops
        libero_object_no_noops: data/labelled/libero_object_no_noops
        libero_goal_no_noops: data/labelled/libero_goal_no_noops
        libero_10_no_noops: data/labelled/libero_10_no_noops
    mimicgen:
      chunk: 4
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
    goal_r0:
      chunk: 8
      sources:
        libero_goal_no_noops: data/labelled/libero_goal_no_noops
      task_ratio:
        push the plate to the front of the stove: 0.0
        put the wine bottle on top of the cabinet: 0.0
    goal_r20:
      chunk: 8
      sources:
        libero_goal_no_noops: data/labelled/libero_goal_no_noops
      task_ratio:
        push the plate to the front of the stove: 0.2
        put the wine bottle on top of the cabinet: 0.2
    goal_r50:
      chunk: 8
      sources:
        libero_goal_no_noops: data/labelled/libero_goal_no_noops
      task_ratio:
        push the plate to the front of the stove: 0.5
        put the wine bottle on top of the cabinet: 0.5
    goal_r100:
      chunk: 8
      sources:
        libero_goal_no_noops: data/labelled/libero_goal_no_noops
      task_ratio:
        push the plate to the front of the stove: 1.0
        put the wine bottle on top of the cabinet: 1.0
    single_Stack:
      chunk: 4
      sources:
        Stack_D0: data/labelled/Stack_D0
    single_StackThree:
      chunk: 4
      sources:
        StackThree_D0: data/labelled/StackThree_D0
    single_Threading:
      chunk: 4
      sources:
        Threading_D0: data/labelled/Threading_D0
eval:
  libero:
    suites:
    - libero_spatial
    - libero_object
    - libero_goal
    - libero_10
    tasks: null
    trials: 50
    workers: 16
    videos_per_task: 2
  mimicgen:
    suites:
    - Coffee_D0
    - Coffee_D1
    - Stack_D0
    - Stack_D1
    - StackThree_D0
    - StackThree_D1
    - Threading_D0
    - ThreePieceAssembly_D0
    - ThreePieceAssembly_D1
    trials: 50
    workers: 16
    videos_per_task: 2
generalization:
  suite: libero_goal
  cross_task:
  - push the plate to the front of the stove
  similar_task:
  - put the wine bottle on top of the cabinet
  ratios:
  - 0
  - 20
  - 50
  - 100
  trials: 50
embeddings:                      # the t-SNE figure: held-out frames of these pretraining datasets
  datasets: [fractal20220817_data, bridge_orig, taco_play, furniture_bench]   # the OXE pretraining corpus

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
- no_scl
- no_aw
- clip_rt
finetune_runs:
  lada-libero: {variant: lada, benchmark: libero}
  no_scl-libero: {variant: no_scl, benchmark: libero}
  no_aw-libero: {variant: no_aw, benchmark: libero}
  clip_rt-libero: {variant: clip_rt, benchmark: libero}
  lada-mimicgen: {variant: lada, benchmark: mimicgen}
  no_scl-mimicgen: {variant: no_scl, benchmark: mimicgen}
  no_aw-mimicgen: {variant: no_aw, benchmark: mimicgen}
  clip_rt-mimicgen: {variant: clip_rt, benchmark: mimicgen}
study_variants:
- lada
- clip_rt
