# The tiny profile: only what differs from params.yaml, for a plumbing check of the whole DAG.
# Every kind of stage runs and every table and figure is written, on the least data; the numbers
# mean nothing. Run it with
#   lada repro --profile smoke            (CI: scripts/smoke_repro.sh; rules: docs/profiles.md)
# Overlay keys: `key: v` overrides a key of params.yaml (mappings merge key by key, anything else
# replaces), `+key: v` adds a key params.yaml lacks, `~key:` removes one.
profile: smoke (tiny)
demos:
  corpora:                       # two corpora feed every stage: one LIBERO suite, one MimicGen variant
    libero_goal: {per_task: 2}   # tasks 1, 4, 9 (Table 1's) and 2, 5 (the generalization study's instructions)
    Stack_D0: {per_task: 2}      # Table 2 and the multi-task study
    +CubeInBox: {tasks: "0", per_task: 2, views: image}   # the real-robot twin (Table R2; params/twin.yaml)
    ~libero_spatial:
    ~libero_object:
    ~libero_10:
    ~libero_90:
    ~Coffee_D0:
    ~Coffee_D1:
    ~Stack_D1:
    ~StackThree_D0:
    ~StackThree_D1:
    ~Threading_D0:
    ~ThreePieceAssembly_D0:
    ~ThreePieceAssembly_D1:
datasets: {~libero_spatial: , ~libero_object: , ~libero_10: , ~libero_90: , ~Coffee_D0: , ~Coffee_D1: ,
           ~Stack_D1: , ~StackThree_D0: , ~StackThree_D1: , ~Threading_D0: , ~ThreePieceAssembly_D0: ,
           ~ThreePieceAssembly_D1: ,
           +CubeInBox: {source: data/demos/CubeInBox/CubeInBox/1.0.0, entry: mimicgen_sim}}
pretrain:
  sources:                       # both corpora (so LIBERO-Goal's held-out instructions too)
    +libero_goal: data/labelled/libero_goal
    ~libero_90:
    ~Coffee_D0:
    ~Coffee_D1:
    ~Stack_D1:
    ~StackThree_D0:
    ~StackThree_D1:
    ~Threading_D0:
    ~ThreePieceAssembly_D0:
    ~ThreePieceAssembly_D1:
  heldout_fraction: 0.3          # every source keeps an episode on each side of the split
  steps: 20
  eval_every: 10
  eval_batches: 2
  checkpoint_every: 10
  optim: {warmup_steps: 2}
finetune:
  heldout_fraction: 0.3
  steps: 20
  eval_every: 10
  eval_batches: 2
  checkpoint_every: 10
  optim: {warmup_steps: 2}
  benchmarks:
    libero:                      # LIBERO-Goal's tasks 1, 4, 9 only (its held-out instructions at ratio 0)
      steps: 20
      sources: {~libero_spatial: , ~libero_object: , ~libero_10: }
    twin: {steps: 20}
    mimicgen:
      steps: 20
      sources: {~Coffee_D0: , ~Coffee_D1: , ~Stack_D1: , ~StackThree_D0: , ~StackThree_D1: , ~Threading_D0: ,
                ~ThreePieceAssembly_D0: , ~ThreePieceAssembly_D1: }
    # the study's fine-tunes on LIBERO-Goal alone, as libero here; r0 would then have no data at all,
    # and r20 too (2 demonstrations a task): every training task stays in (the smoke profile
    # exercises the stages, it measures nothing)
    goal_r0: {steps: 10, sources: {~libero_spatial: , ~libero_object: , ~libero_10: },
              source_ratio: {libero_goal: 1.0}}
    goal_r20: {steps: 10, sources: {~libero_spatial: , ~libero_object: , ~libero_10: }, source_ratio: {libero_goal: 1.0}}
    goal_r50: {steps: 10, sources: {~libero_spatial: , ~libero_object: , ~libero_10: }, source_ratio: {libero_goal: 1.0}}
    goal_counterpart: {steps: 10, sources: {~libero_spatial: , ~libero_object: , ~libero_10: }}
    single_Stack: {steps: 10, heldout_fraction: 0.3}
    # the study stage trains all three single-task models; at this scale the multi-task study
    # evaluates Stack alone, and these two train on Stack_D0, which is all the MimicGen data here
    single_StackThree: {steps: 10, heldout_fraction: 0.3, sources: {~StackThree_D0: , +Stack_D0: data/labelled/Stack_D0}}
    single_Threading: {steps: 10, heldout_fraction: 0.3, sources: {~Threading_D0: , +Stack_D0: data/labelled/Stack_D0}}
eval:
  libero:                        # one episode a task: LIBERO-Goal's 1, 4, 9 (Table 1's other columns: not measured)
    suites: [libero_goal]
    tasks: {~libero_spatial: , ~libero_object: , ~libero_10: }
    trials: 1
    +protocol: {max_steps: 24}   # episodes cut at 24 steps: a rollout is exercised, not solved
  mimicgen:                      # one episode: Stack_D0 (Table 2's other columns: not measured)
    suites: [Stack_D0]
    trials: 1
    +protocol: {max_steps: 24}
generalization: {trials: 1}
robustness: {trials: 1}          # one episode a family (eval.libero's one)
twin: {trials: 1, protocol: {max_steps: 24}}   # one 24-step episode a family
embeddings:
  datasets: [libero_goal, Stack_D0]
multitask:
  tasks: {~StackThree: , ~Threading: }
variants: [lada, clip_rt]        # the method and the baseline on LIBERO (Table 3's ablation rows: not measured)
runs: [lada, clip_rt, lada-s1]   # one seed replica: Table 1's pooled-over-seeds row and its bootstrap run
mimicgen_variants: [lada]        # Table 2 and the multi-task study's multi-task model: LaDA's
finetune_runs: {~no_scl-libero: , ~no_aw-libero: , ~no_scl-mimicgen: , ~clip_rt-mimicgen: ,
                ~no_scl-s1-libero: , ~no_aw-s1-libero: , ~clip_rt-s1-libero: , ~lada-s2-libero: ,
                ~no_scl-s2-libero: , ~no_aw-s2-libero: , ~clip_rt-s2-libero: ,
                +lada-twin: {variant: lada, benchmark: twin},
                ~clip_rt-goal_r0: , ~clip_rt-goal_r20: , ~clip_rt-goal_r50: , ~clip_rt-goal_counterpart: }
twin_variants: [lada]            # every kind of stage runs here, the twin's too (params/twin.yaml)
study_variants: [lada]           # the two studies' stages for LaDA (their CLIP-RT* bars: not measured)
