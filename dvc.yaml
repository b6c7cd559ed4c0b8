# The study as a DAG. Every stage is `lada <stage>` (pipeline/stages/), a pure function of its
# params and deps writing the outs declared here. `dvc repro` (or `lada repro`, which groups the
# stage runs under one MLflow parent run) regenerates every table and figure in reports/.
# A list or stage body that several stages share is written once, as a YAML anchor (&x, *x, and
# `<<: *x` to merge a body and override its keys): DVC's `${...}` cannot stand for a whole deps
# list or append to one (a list only feeds foreach/matrix), so templating alone cannot share one.
stages:
  demos:                                   # scripted-expert demonstrations, recorded then rendered
    foreach: ${demos.corpora}
    do:
      cmd: >-
        lada demos --suite ${key} --tasks ${item.tasks} --per-task ${item.per_task}
        --workers ${demos.workers} --frame-stride ${demos.frame_stride}
        --image-encoding ${demos.image_encoding} --views ${item.views} --out data/demos/${key}
      deps:                                # lada/sim: lada.sim.demos.recording_sources() (not the evaluator); then
                                           # the RLDS writer and the stage module (tests/test_flows.py)
        - lada/sim/__init__.py
        - lada/sim/base.py
        - lada/sim/demos.py
        - lada/sim/experts
        - lada/sim/libero.py
        - lada/sim/meshes.py
        - lada/sim/mimicgen
        - lada/sim/perturb.py
        - lada/sim/render.py
        - lada/sim/scene_env.py
        - lada/sim/substep.py
        - lada/sim/substep_kernel.py
        - lada/data/rlds.py
        - lada/data/rlds_features.py
        - lada/data/tfrecord_io.py
        - lada/fileio.py
        - pipeline/stages/demos.py
      params:
        - render
        - demos.workers
        - demos.frame_stride
        - demos.image_encoding
        - demos.corpora.${key}
      outs:
        - data/demos/${key}:
            persist: true                  # resumable: a killed run keeps its finished episodes
      metrics:
        - reports/metrics/demos@${key}.json:
            cache: false

  ingest:                                  # RLDS -> FRAMES_SCHEMA Parquet, manifest, quarantine, stats
    foreach: ${datasets}
    do:
      cmd: lada ingest --source ${item.source} --dataset ${item.entry} --name ${key} --out data/frames/${key}
      deps:
        - ${item.source}
        - lada/data
        - lada/hashing.py
        - lada/fileio.py
        - lada/actions.py
        - pipeline/stages/data.py
      params:
        - ingest
        - datasets.${key}
      outs:
        - data/frames/${key}

  label:                                   # Π: primitive ids + descriptions, vocabulary, histograms
    cmd: lada label --frames-root data/frames --out data/labelled
    deps:
      - data/frames
      - lada/primitives.py
      - lada/data
      - lada/hashing.py
      - lada/fileio.py
      - lada/actions.py
      - pipeline/stages/data.py
    params:
      - primitives
    outs:
      - data/labelled

  features:                                # the frozen image trunk's features of every frame (lada.data.features)
    foreach: ${datasets}
    do:
      cmd: lada features --frames data/frames/${key} --out data/features/${key}
      deps:
        - data/frames/${key}
        - lada/data/features.py
        - lada/inference.py
        - lada/data/frames.py
        - lada/data/schema.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/model_configs
        - lada/towers.py
        - lada/fileio.py
        - pipeline/stages/features.py
      params:
        - model
      outs:
        - data/features/${key}
      metrics:
        - reports/metrics/features@${key}.json:
            cache: false

  pretrain:                                # the LaDA objective and its ablations, CLIP-RT*, under each seed
    foreach: ${runs}                       # <variant> and its seed replicas <variant>-s<seed> (params runs)
    do:
      cmd: lada pretrain --variant ${item} --resume-auto     # an interrupted repro continues its checkpoint
      deps:
        - data/labelled
        - data/features
        - lada/train
        - lada/variants.py
        - lada/data/features.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/baselines/clip_rt.py
        - lada/primitives.py
        - lada/data/frames.py
        - lada/data/schema.py
        - pipeline/stages/train.py
      params:
        - seed
        - model
        - primitives
        - pretrain
      outs:
        - models/pretrain/${item}:
            persist: true                  # kept across an interrupted run: --resume-auto continues it
      metrics:
        - reports/metrics/pretrain@${item}.json:
            cache: false
      plots:
        - reports/curves/pretrain@${item}.csv:
            cache: false
            x: step

  finetune:                                # MLP action head, L1 on action chunks (CLIP-RT*: its own)
    foreach: ${finetune_runs}              # <variant>-<benchmark>: params finetune_runs
    do:
      cmd: lada finetune --variant ${item.variant} --benchmark ${item.benchmark} --resume-auto
      deps: &finetune_deps                 # finetune_study's too
        - models/pretrain/${item.variant}
        - data/labelled
        - data/features
        - lada/train
        - lada/variants.py
        - lada/data/features.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/baselines/clip_rt.py
        - lada/primitives.py
        - lada/data/frames.py
        - lada/data/schema.py
        - pipeline/stages/train.py
      params:
        - seed
        - model
        - primitives
        - finetune.heldout_fraction
        - finetune.batch_size
        - finetune.steps
        - finetune.eval_every
        - finetune.eval_batches
        - finetune.optim
        - finetune.augment
        - finetune.normalization
        - finetune.threads
        - finetune.freeze
        - finetune.inputs
        - finetune.feature_root
        - finetune.benchmarks.${item.benchmark}
      outs:
        - models/finetune/${item.variant}-${item.benchmark}:
            persist: true                  # as pretrain: an interrupted fine-tune resumes
      metrics:
        - reports/metrics/finetune@${item.variant}-${item.benchmark}.json:
            cache: false
      plots:
        - reports/curves/finetune@${item.variant}-${item.benchmark}.csv:
            cache: false
            x: step

  finetune_study:                          # the multi-task study's fine-tunes: one process per variant runs all three
    matrix:                                # (one MLflow run each, finetune@<variant>-<benchmark>), so the
      variant: ${study_variants}           # short runs do not each pay a process and MLflow start-up.
    # A matrix of one axis: the stage names of a foreach over study_variants (finetune_study@<variant>),
    # with ${item.variant} as in finetune, whose deps list it shares. DVC cannot expand a params list
    # into several entries of one stage's outs, so the three fine-tunes are listed below. The
    # generalization study's fine-tunes train at Table 1's budget: stages of their own (finetune_runs).
    cmd: >-
      lada finetune --variant ${item.variant} --resume-auto
      --benchmark single_Stack,single_StackThree,single_Threading
    deps: *finetune_deps
    params:
      - seed
      - model
      - primitives
      - finetune.heldout_fraction
      - finetune.batch_size
      - finetune.steps
      - finetune.eval_every
      - finetune.eval_batches
      - finetune.optim
      - finetune.augment
      - finetune.normalization
      - finetune.threads
      - finetune.freeze
      - finetune.inputs
      - finetune.feature_root
      - finetune.benchmarks.single_Stack
      - finetune.benchmarks.single_StackThree
      - finetune.benchmarks.single_Threading
    outs:
      - models/finetune/${item.variant}-single_Stack:
          persist: true
      - models/finetune/${item.variant}-single_StackThree:
          persist: true
      - models/finetune/${item.variant}-single_Threading:
          persist: true
    metrics:
      - reports/metrics/finetune@${item.variant}-single_Stack.json:
          cache: false
      - reports/metrics/finetune@${item.variant}-single_StackThree.json:
          cache: false
      - reports/metrics/finetune@${item.variant}-single_Threading.json:
          cache: false
    plots:
      - reports/curves/finetune@${item.variant}-single_Stack.csv:
          cache: false
          x: step
      - reports/curves/finetune@${item.variant}-single_StackThree.csv:
          cache: false
          x: step
      - reports/curves/finetune@${item.variant}-single_Threading.csv:
          cache: false
          x: step

  eval_libero:                             # Table 1 and Table 3 rows: every run of params runs
    foreach: ${runs}
    do: &eval                              # eval_mimicgen: the same stage for benchmark mimicgen
      vars:
        - benchmark: libero
      cmd: >-
        lada eval --benchmark ${benchmark} --variant ${item} --checkpoint models/finetune/${item}-${benchmark}/model.pt
        --out data/eval/${benchmark}/${item}
      deps:
        - models/finetune/${item}-${benchmark}
        - lada/sim
        - lada/policy.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/stats.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/data/features.py
        - lada/train
        - lada/variants.py
        - lada/baselines/clip_rt.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/primitives.py
        - lada/actions.py
        - lada/data/frames.py
        - lada/data/schema.py
        - pipeline/stages/evaluate.py
      params:
        - profile
        - render
        - eval.${benchmark}
      outs:
        - data/eval/${benchmark}/${item}
      metrics:
        - reports/metrics/eval_${benchmark}@${item}.json:
            cache: false

  eval_mimicgen:                           # Table 2 rows: params mimicgen_variants
    foreach: ${mimicgen_variants}
    do:
      <<: *eval                            # eval_libero's stage (YAML merge key) with its own benchmark
      vars:
        - benchmark: mimicgen

  eval_generalization:                     # the generalization figure (LIBERO-Goal)
    foreach: ${study_variants}
    do:
      cmd: lada eval_generalization --variant ${item} --out data/eval/generalization
      deps:
        - models/finetune/${item}-goal_r0        # the bars of params generalization.models
        - models/finetune/${item}-goal_r20
        - models/finetune/${item}-goal_r50
        - models/finetune/${item}-libero         # Table 1's model: the 100 % bar (the paper profile's control)
        - models/finetune/${item}-goal_counterpart
        - lada/sim
        - lada/policy.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/stats.py
        - pipeline/stages/studies.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/data/features.py
        - lada/train
        - lada/variants.py
        - lada/baselines/clip_rt.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/primitives.py
        - lada/actions.py
        - lada/data/frames.py
        - lada/data/schema.py
        - pipeline/stages/evaluate.py
      params:
        - profile
        - render
        - generalization
        - eval.libero.workers
      outs:
        - data/eval/generalization/${item}
      metrics:
        - reports/metrics/eval_generalization@${item}.json:
            cache: false

  mimicgen_multitask:                      # the single- vs multi-task figure (MimicGen)
    foreach: ${study_variants}
    do:
      cmd: lada mimicgen_multitask --variant ${item} --out data/eval/multitask
      deps:
        - models/finetune/${item}-single_Stack
        - models/finetune/${item}-single_StackThree
        - models/finetune/${item}-single_Threading
        - reports/metrics/eval_mimicgen@${item}.json
        - lada/sim
        - lada/policy.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/stats.py
        - pipeline/stages/studies.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/data/features.py
        - lada/train
        - lada/variants.py
        - lada/baselines/clip_rt.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/primitives.py
        - lada/actions.py
        - lada/data/frames.py
        - lada/data/schema.py
        - pipeline/stages/evaluate.py
      params:
        - profile
        - render
        - multitask
        - eval.mimicgen
      outs:
        - data/eval/multitask/${item}
      metrics:
        - reports/metrics/mimicgen_multitask@${item}.json:
            cache: false

  experts_robustness:                      # Table R's expert row: once, read by every eval_robustness
    cmd: lada experts_robustness
    deps:
      - lada/sim
      - lada/stats.py
      - lada/data/rlds.py                  # lada.sim.demos.report
      - lada/data/rlds_features.py
      - lada/data/tfrecord_io.py
      - lada/fileio.py
      - pipeline/stages/robustness.py
    params:
      - profile
      - robustness
      - eval.libero.suites
      - eval.libero.tasks
      - eval.libero.workers
    metrics:
      - reports/metrics/experts_robustness.json:
          cache: false

  eval_robustness:                         # the robustness table (docs/robustness.md)
    foreach: ${variants}
    do:
      cmd: lada eval_robustness --variant ${item} --out data/eval/robustness
      deps:
        - models/finetune/${item}-libero
        - reports/metrics/eval_libero@${item}.json
        - reports/metrics/experts_robustness.json
        - lada/sim
        - lada/policy.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/stats.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/data/features.py
        - lada/train
        - lada/variants.py
        - lada/baselines/clip_rt.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/primitives.py
        - lada/actions.py
        - lada/data/frames.py
        - lada/data/schema.py
        - lada/data/rlds.py                # the experts' block: lada.sim.demos.report
        - lada/data/rlds_features.py
        - lada/data/tfrecord_io.py
        - pipeline/stages/robustness.py
        - pipeline/stages/evaluate.py
      params:
        - profile
        - render
        - robustness
        - eval.libero
      outs:
        - data/eval/robustness/${item}
      metrics:
        - reports/metrics/eval_robustness@${item}.json:
            cache: false

  eval_twin:                               # Table R2: the real-robot twin (docs/robustness.md)
    foreach: ${twin_variants}
    do:
      cmd: lada eval_twin --variant ${item} --out data/eval/twin
      deps:
        - models/finetune/${item}-twin
        - lada/sim
        - lada/policy.py
        - lada/inference.py
        - lada/hashing.py
        - lada/fileio.py
        - lada/stats.py
        - lada/model.py
        - lada/spatial.py
        - lada/obs_inputs.py
        - lada/towers.py
        - lada/data/features.py
        - lada/train
        - lada/variants.py
        - lada/baselines/clip_rt.py
        - lada/losses.py
        - lada/soft_labels.py
        - lada/primitives.py
        - lada/actions.py
        - lada/data/frames.py
        - lada/data/schema.py
        - lada/data/rlds.py                # the experts' block: lada.sim.demos.report
        - lada/data/rlds_features.py
        - lada/data/tfrecord_io.py
        - pipeline/stages/robustness.py
        - pipeline/stages/evaluate.py
      params:
        - profile
        - render
        - twin
        - eval.mimicgen
      outs:
        - data/eval/twin/${item}
      metrics:
        - reports/metrics/eval_twin@${item}.json:
            cache: false

  embeddings:                              # the t-SNE figure
    cmd: lada embeddings --checkpoint models/pretrain/lada/model.pt   # frames: params embeddings.datasets
    deps:
      - models/pretrain/lada
      - data/labelled
      - lada/embeddings.py
      - lada/model.py
      - lada/spatial.py
      - lada/obs_inputs.py
      - lada/towers.py
      - lada/data/features.py
      - lada/inference.py
      - lada/policy.py
      - lada/hashing.py
      - lada/fileio.py
      - lada/train
      - lada/variants.py
      - lada/baselines/clip_rt.py
      - lada/losses.py
      - lada/soft_labels.py
      - lada/primitives.py
      - lada/actions.py
      - lada/data/frames.py
      - lada/data/schema.py
      - pipeline/stages/embeddings.py
    params:
      - pretrain.heldout_fraction
      - pretrain.sources
      - embeddings
    outs:
      - reports/figures/tsne.png:
          cache: false
    metrics:
      - reports/metrics/embeddings.json:
          cache: false

  tables:                                  # Tables 1-3 (Markdown + LaTeX) and the figures
    cmd: lada tables --metrics-dir reports/metrics --curves-dir reports/curves --out reports
    deps:
      - reports/metrics
      - reports/curves
      - lada/report.py
      - lada/report_robustness.py
      - lada/report_generalization.py
      - lada/report_seeds.py
      - lada/report_rows.py
      - lada/variants.py
      - lada/obs_inputs.py                 # lada.variants' CLIP-RT* context (lazily)
      - lada/spatial.py
      - lada/soft_labels.py
      - lada/baselines/clip_rt.py
      - lada/stats.py
      - lada/reported.py
      - lada/fileio.py
      - pipeline/stages/report.py
    params:
      - profile
      - variants
      - mimicgen_variants
    outs:
      - reports/tables:
          cache: false
      - reports/figures/generalization.png:
          cache: false
      - reports/figures/mimicgen_multitask.png:
          cache: false
      - reports/figures/libero_seeds.png:
          cache: false
      - reports/figures/curves_pretrain.png:
          cache: false
      - reports/figures/curves_finetune.png:
          cache: false
