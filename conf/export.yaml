# Export a trained GP predictor to TorchScript, torch.export and C; every artifact is read
# back and checked against the numpy oracle on 10k in-domain inputs (1e-10 normwise).
#   python scripts/export.py run=outputs/train/2026-12-13/10-00-00        # sr/sgpr or exact run
#   python scripts/export.py spec=predictor_spec.pt out=deploy formats=[torchscript,c]
#   python scripts/export.py spec=predictor_spec.pt 'c_flags=["-march=native","-ffp-contract=fast"]'
#   (quote each flag: Hydra's override grammar does not take a bare '=' inside a list)
spec: null              # a predictor_spec.pt (written by model=sr / model=sgpr runs)
run: null               # a training run dir: its predictor_spec.pt, else its exact model.pt
out: null               # output folder; null: the Hydra run dir below
formats: [torchscript, torch_export, c]
compile_c: true         # also build libnapas_ff.so (needs cc/gcc/clang) and check it
c_flags: []             # extra C compiler flags, e.g. ["-march=native","-ffp-contract=fast"];
                        # add -fopenmp for batch calls over OMP_NUM_THREADS threads
clamp_factor: 5.0       # exact model only: |output| bound = clamp_factor * max |y_train|
check:
  n: 10000              # random inputs, uniform in the training-domain box
  rtol: 1.0e-10         # max |y - y_ref| <= rtol * max |y_ref|
  seed: 0

hydra:
  run:
    dir: outputs/export/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
