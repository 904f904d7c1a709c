# Import a lab's own file (Simulink, dSPACE, MATLAB v7.3, CSV, or a canonical .npz/.mat)
# into the canonical log or grid format, and print what was read (napas_gpt.data.lab):
#   python scripts/import_data.py in=run42.mat mapping=mylab out=run42.npz
in: ???          # the lab's file (.mat v7 or v7.3, .npz, .csv)
mapping: null    # conf/data/{log,grid}_mapping/<name>.yaml, or a path to a mapping .yaml; null: canonical
kind: null       # log | grid; null: the mapping's group (canonical: what the file holds)
out: null        # the canonical file to write (.npz or .mat); null: only print the summary
hydra:
  run:
    dir: outputs/import_data/${now:%Y-%m-%d}/${now:%H-%M-%S}
  output_subdir: null
  job:
    chdir: false
