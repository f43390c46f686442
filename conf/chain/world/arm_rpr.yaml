# Revolute, prismatic, revolute (kpservo/sim/chain.py arm_rpr).
# Fields: ChainWorldConf (kpservo/pipeline/chain_appconfig.py).
name: arm_rpr
seed: 0
