name: exact
num_inducing: null
selection: null
