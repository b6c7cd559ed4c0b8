# The paper's profile: only what differs from params.yaml at the paper's scale. Run it with
#   lada repro --profile paper            (docs/profiles.md: the rules, where the results go)
# Needs: a local OpenCLIP ViT-L-14 checkpoint at model.pretrained, Open X-Embodiment and OpenVLA's
# libero_*_no_noops RLDS under /data/oxe (edit `datasets`), GPUs (training stages run under
# torchrun: see the README).
# Overlay keys: `key: v` overrides a key of params.yaml (mappings merge key by key, anything else
# replaces), `+key: v` adds a key params.yaml lacks, `~key:` removes one.
profile: paper (ViT-L/14, OXE, 50 trials)
model: {clip_model: ViT-L-14, pretrained: checkpoints/open_clip_ViT-L-14-openai.pt, freeze: none, image_pool: avg}
render:                          # robosuite's defaults: reflections, multisampling, full meshes
  reflections: true
  multisample: true
  meshes: full
  image_size: {libero: 256}      # OpenVLA-OFT's 256² LIBERO frames (MimicGen stays 84², as Phoenix)
demos:                           # scripted-expert demonstrations: MimicGen only (LIBERO's come from OXE)
  workers: 16
  corpora:
    ~libero_spatial:
    ~libero_object:
    ~libero_goal:
    ~libero_10:
    ~libero_90:
    Coffee_D0: {per_task: 1000}
    Coffee_D1: {per_task: 1000}
    Stack_D0: {per_task: 1000}
    Stack_D1: {per_task: 1000}
    StackThree_D0: {per_task: 1000}
    StackThree_D1: {per_task: 1000}
    Threading_D0: {per_task: 1000}
    ThreePieceAssembly_D0: {per_task: 1000}
    ThreePieceAssembly_D1: {per_task: 1000}
    +CubeInBox: {tasks: "0", per_task: 100, views: image}   # the paper's real robot: 100 human demonstrations
datasets:                        # LIBERO from OpenVLA's no-noops RLDS; pretraining from four OXE datasets,
  ~libero_spatial:               # those whose action conventions lada/data/oxe_registry.yaml converts
  ~libero_object:                # without guessing (it says why the others are left out)
  ~libero_goal:
  ~libero_10:
  ~libero_90:
  +fractal20220817_data: {source: /data/oxe/fractal20220817_data/0.1.0, entry: fractal20220817_data}
  +bridge_orig: {source: /data/oxe/bridge_orig/1.0.0, entry: bridge_orig}
  +taco_play: {source: /data/oxe/taco_play/0.1.0, entry: taco_play}
  +furniture_bench:
    source: /data/oxe/furniture_bench_dataset_converted_externally_to_rlds/0.1.0
    entry: furniture_bench_dataset_converted_externally_to_rlds
  +libero_spatial_no_noops: {source: /data/oxe/libero_spatial_no_noops/1.0.0, entry: libero_spatial_no_noops}
  +libero_object_no_noops: {source: /data/oxe/libero_object_no_noops/1.0.0, entry: libero_object_no_noops}
  +libero_goal_no_noops: {source: /data/oxe/libero_goal_no_noops/1.0.0, entry: libero_goal_no_noops}
  +libero_10_no_noops: {source: /data/oxe/libero_10_no_noops/1.0.0, entry: libero_10_no_noops}
  +CubeInBox: {source: data/demos/CubeInBox/CubeInBox/1.0.0, entry: mimicgen_sim}   # the twin's (params/twin.yaml)
ingest: {image_size: 224}        # frames resized to CLIP's 224² input at ingest
pretrain:
  feature_root: null             # ViT-L/14 trains end to end (model.freeze: none)
  augment: {enabled: true}       # OpenVLA's image augmentation, as its fine-tuning
  ~threads:                      # the code's default (lada.train.config: 1 CPU thread a process)
  ~soft_weights:                 # the code's default (1, 1, 1): docs/contrastive.md
  sources:                       # the OXE corpus instead of libero_90 + MimicGen demonstrations
    ~libero_90:
    ~Coffee_D0:
    ~Coffee_D1:
    ~Stack_D0:
    ~Stack_D1:
    ~StackThree_D0:
    ~StackThree_D1:
    ~Threading_D0:
    ~ThreePieceAssembly_D0:
    ~ThreePieceAssembly_D1:
    +fractal20220817_data: data/labelled/fractal20220817_data
    +bridge_orig: data/labelled/bridge_orig
    +taco_play: data/labelled/taco_play
    +furniture_bench: data/labelled/furniture_bench
  +source_weights:               # sampling weight per source: OpenVLA's mixture weights
    fractal20220817_data: 0.54087122203
    bridge_orig: 1.0
    taco_play: 2.0
    furniture_bench: 0.1
  heldout_fraction: 0.01
  batch_size: 1024
  steps: 100000
  eval_every: 2000
  eval_batches: 16
  checkpoint_every: 2000
  optim: {lr: 0.0001, warmup_steps: 2000}
finetune:
  ~threads:                      # the code's default, as pretrain
  heldout_fraction: 0.05
  batch_size: 256
  steps: 30000                   # every benchmark's: none sets its own (the ~steps below)
  eval_every: 2000
  eval_batches: 4
  checkpoint_every: 2000
  optim: {lr: 0.0001, warmup_steps: 1000}
  normalization: q01_q99         # OpenVLA's action normalization (1st-99th percentile)
  augment: {enabled: true}       # OpenVLA's image augmentation
  freeze: none                   # the paper fine-tunes the CLIP towers too: no feature cache
  feature_root: null
  benchmarks:
    libero:                      # all four suites' demonstrations, every task (no held-out instruction)
      ~steps:
      ~task_ratio:
      sources:
        ~libero_spatial:
        ~libero_object:
        ~libero_goal:
        ~libero_10:
        +libero_spatial_no_noops: data/labelled/libero_spatial_no_noops
        +libero_object_no_noops: data/labelled/libero_object_no_noops
        +libero_goal_no_noops: data/labelled/libero_goal_no_noops
        +libero_10_no_noops: data/labelled/libero_10_no_noops
    mimicgen: {~steps: }
    twin: {~steps: }
    # the generalization study on the full suites: ratio r scales all eight LIBERO-Goal training tasks
    # libero (every task, held-out instructions included) is its control bar, goal_counterpart (Table
    # 1's recipe without the two held-out instructions) its 100 % bar
    goal_r0:
      ~steps:
      sources: &paper_sources
        ~libero_spatial:
        ~libero_object:
        ~libero_goal:
        ~libero_10:
        +libero_spatial_no_noops: data/labelled/libero_spatial_no_noops
        +libero_object_no_noops: data/labelled/libero_object_no_noops
        +libero_goal_no_noops: data/labelled/libero_goal_no_noops
        +libero_10_no_noops: data/labelled/libero_10_no_noops
      source_ratio: {~libero_goal: , +libero_goal_no_noops: 0.0}   # all eight training tasks at r
    goal_r20:
      ~steps:
      sources: *paper_sources
      source_ratio: {~libero_goal: , +libero_goal_no_noops: 0.2}   # all eight training tasks at r
    goal_r50:
      ~steps:
      sources: *paper_sources
      source_ratio: {~libero_goal: , +libero_goal_no_noops: 0.5}   # all eight training tasks at r
    goal_counterpart:            # Table 1's recipe without the two held-out instructions
      ~steps:
      sources: *paper_sources
      +exclude_instructions: ["push the plate to the front of the stove", "put the wine bottle on top of the cabinet"]
    single_Stack: {~steps: , ~heldout_fraction: }          # finetune.steps and finetune.heldout_fraction
    single_StackThree: {~steps: , ~heldout_fraction: }
    single_Threading: {~steps: , ~heldout_fraction: }
eval:                            # the paper's protocol: every task, 50 trials each
  libero:
    ~envs_per_worker:            # one env a worker (the code's default)
    ~envs_per_worker_by_variant:
    tasks: null                  # null: all 10 tasks of each suite
    trials: 50
    workers: 16
    videos_per_task: 2
  mimicgen:
    ~envs_per_worker:
    ~envs_per_worker_by_variant:
    suites: [Coffee_D0, Coffee_D1, Stack_D0, Stack_D1, StackThree_D0, StackThree_D1, Threading_D0,
             ThreePieceAssembly_D0, ThreePieceAssembly_D1]
    trials: 50
    workers: 16
    videos_per_task: 2
generalization:
  models: {r100: goal_counterpart, control: libero}   # the paper's Table 1 model trains every task
  trials: 50
robustness:                      # every LIBERO-PRO perturbation and two visual families, 50 init states a task
  trials: 50
  families:
    +object: {pro: object}
    +lan: {pro: lan}
    +task: {pro: task}
    +camera: {perturb: "camera:0.05"}
twin: {trials: 50}               # 50 init states a family, as every other evaluation here
embeddings:
  datasets: [fractal20220817_data, bridge_orig, taco_play, furniture_bench]   # the OXE pretraining corpus
mimicgen_variants: [lada, no_scl, no_aw, clip_rt]   # Table 2: every variant on MimicGen
finetune_runs:
  +no_aw-mimicgen: {variant: no_aw, benchmark: mimicgen}
  +lada-twin: {variant: lada, benchmark: twin}   # the real-robot twin, as params/twin.yaml adds it
twin_variants: [lada]                              # the paper's robot ran LaDA alone
