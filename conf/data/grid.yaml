# path: a canonical grid dataset (.npz or .mat, see README). null: generate one on the twin.
path: null
n_train: 3600          # paper: 5 repetitions subsampled to 3600 points
val_experiment: null   # held-out repetition; null = the last one
seed: 0
