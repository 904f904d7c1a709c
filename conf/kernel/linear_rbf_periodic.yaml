name: linear_rbf_periodic
