name: linear_rbf
