#include <torch/script.h>
#include <ATen/Parallel.h>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <ctime>
#include <fstream>
#include <vector>

static double now_ns()
{
    return std::chrono::duration<double, std::nano>(
               std::chrono::steady_clock::now().time_since_epoch()).count();
}

static double cpu_ns()
{
    timespec t;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    return double(t.tv_sec) * 1e9 + double(t.tv_nsec);
}

static double median(std::vector<double> v)
{
    std::sort(v.begin(), v.end());
    return v[v.size() / 2];
}

/* usage: driver predictor.pt inputs.bin n_rows single_calls batch_repeats threads */
int main(int argc, char **argv)
{
    if (argc != 7) {
        return 2;
    }
    const long n = std::atol(argv[3]);
    const int calls = std::atoi(argv[4]), reps = std::atoi(argv[5]);
    const int threads = std::atoi(argv[6]);
    std::vector<double> w(8 * n);
    std::ifstream fh(argv[2], std::ios::binary);
    if (!fh.read(reinterpret_cast<char *>(w.data()), std::streamsize(sizeof(double) * w.size()))) {
        return 3;
    }
    c10::InferenceMode guard; /* a real-time caller needs no autograd bookkeeping */
    torch::jit::Module m = torch::jit::load(argv[1]);
    m.eval();
    const auto all = torch::from_blob(w.data(), {n, 8}, torch::kFloat64);
    at::set_num_threads(1);
    std::vector<torch::jit::IValue> one{all.slice(0, 0, 1).clone()};
    double acc = 0.0;
    for (int i = 0; i < 2000; ++i) { /* TorchScript optimises on its first calls */
        acc += m.forward(one).toTensor().item<double>();
    }
    std::vector<double> ts(calls);
    for (int i = 0; i < calls; ++i) {
        const double t0 = now_ns();
        const auto y = m.forward(one);
        ts[i] = now_ns() - t0;
    }
    std::printf("single_ns %.1f", median(ts));
    std::vector<torch::jit::IValue> big{all};
    for (int t : {1, threads}) {
        at::set_num_threads(t);
        for (int i = 0; i < 3; ++i) {
            acc += m.forward(big).toTensor()[0].item<double>();
        }
        std::vector<double> tb(reps), tc(reps);
        for (int r = 0; r < reps; ++r) {
            const double t0 = now_ns(), c0 = cpu_ns();
            const auto y = m.forward(big);
            tb[r] = now_ns() - t0;
            tc[r] = cpu_ns() - c0;
        }
        std::printf(" batch%d_ns %.1f batch%d_min_ns %.1f batch%d_cpu_ns %.1f", t, median(tb), t,
                    *std::min_element(tb.begin(), tb.end()), t, median(tc));
    }
    std::printf(" checksum %.17g\n", acc);
    return 0;
}
