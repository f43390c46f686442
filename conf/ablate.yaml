# experiments/ablate.py: sweeps over the batch engine. Schema (every field typed and
# commented): AblateConf in kpservo/batch/ablation/config.py; unknown keys and wrong types
# fail at start-up. Pick an ablation: python experiments/ablate.py ablation=paper
defaults:
  - ablate_schema
  - ablation: smoke
  - override hydra/launcher: local
  - _self_

hydra:
  run:
    dir: outputs/ablate/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/ablate/${name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    aggregate:
      # summary.csv / summary.md / plots when the run or the whole sweep ends
      _target_: kpservo.batch.ablation.AggregateCallback
