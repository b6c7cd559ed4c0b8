# The real-robot experiment's twin (Table R2, docs/robustness.md) on top of the default profile:
# its demonstrations, its fine-tune from LaDA's pretraining and eval_twin@lada. The default run
# leaves this chain out to fit issue 19's time budget (~1000 stage seconds in the 1e9ef89 run:
# demos@CubeInBox 111, finetune@lada-twin 238, eval_twin@lada 655). Run it with
#   lada repro --profile twin
# It re-runs the whole study, not only this chain: the profile value below is a param of every
# evaluation stage, and CubeInBox's frames feed `label`, whose data/labelled every training stage
# depends on (docs/robustness.md). Overlay rules: docs/profiles.md.
profile: default (small-scale) + twin
demos:
  corpora:
    +CubeInBox: {tasks: "0", per_task: 40, views: image}        # paper: 100 human demonstrations
datasets:
  +CubeInBox: {source: data/demos/CubeInBox/CubeInBox/1.0.0, entry: mimicgen_sim}
finetune_runs:
  +lada-twin: {variant: lada, benchmark: twin}    # from models/pretrain/lada, as the paper's robot
twin_variants: [lada]                             # the paper's robot ran LaDA alone
