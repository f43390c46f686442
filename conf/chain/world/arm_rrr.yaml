# Three revolute joints, axes not all parallel (a small industrial arm's first three joints:
# kpservo/sim/chain.py arm_rrr). Fields: ChainWorldConf (kpservo/pipeline/chain_appconfig.py).
name: arm_rrr
seed: 0
