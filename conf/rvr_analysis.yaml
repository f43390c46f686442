# experiments/rvr_analysis.py: Tables I–II and Figs. 6–7 over RVR+ recordings (paper Sec. III-B).
# Every field is typed and documented in experiments/rvr_analysis.py (RVRAnalysisConf); unknown
# keys and wrong types fail at start-up. Canonical outputs:
#   python experiments/rvr_analysis.py hydra.run.dir=results/rvr_analysis
defaults:
  - rvr_analysis_schema
  - _self_

source: sim                 # sim: record 5 + 5 sequences on the twin first; recordings: read `recordings`
recordings: []              # recording folders (scripts/rvr_run.py record-* writes them)
methods: [xfeat+rotref, lk, sift]

hydra:
  run:
    dir: outputs/rvr_analysis/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/rvr_analysis/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
