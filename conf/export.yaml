# Export a trained GP predictor to TorchScript, torch.export and C; every artifact is read
# back and checked against the numpy oracle on check.n in-domain inputs (check.rtol normwise).
#   python scripts/export.py run=outputs/train/<date>/<time>        # sr/sgpr or exact run
#   python scripts/export.py spec=predictor_spec.pt out=deploy formats=[torchscript,c]
#   python scripts/export.py spec=predictor_spec.pt 'c_flags=["-march=native","-ffp-contract=fast"]'
#   (quote each flag: Hydra's override grammar does not take a bare '=' inside a list;
#   add -fopenmp for batch calls over OMP_NUM_THREADS threads)
# Keys (spec, run, out, formats, compile_c, c_flags, clamp_factor, check.n/rtol/seed) and
# their defaults: napas_gpt.export.config.ExportConfig (base_export).
defaults:
  - base_export
  - _self_

hydra:
  run:
    dir: outputs/export/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
