# A random chain of 2-4 joints of either type with random axes and link lengths, drawn from the
# seed (kpservo/sim/chain.py random_chain). Fields: ChainWorldConf (kpservo/pipeline/chain_appconfig.py).
name: random
seed: 0
