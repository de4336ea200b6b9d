/* MKL's kernels for Intel CPUs, on an AMD CPU: study/pipeline.py preloads this into the queue's sweeps.
 *
 * torch's CPU build links Intel MKL (2024.2 in torch 2.13.0), which asks mkl_serv_intel_cpu_true()
 * whether the CPU is Intel's and, where it is not, runs slower generic code. The function is reached
 * through libtorch_cpu.so's PLT (objdump -R lists a JUMP_SLOT for it), so a preloaded definition
 * replaces it; MKL still picks among its kernels by the CPU's own feature flags (cpuid), so an AVX2
 * CPU gets the AVX2 kernels. Measured on the AMD EPYC of sessions 10-13 (Zen 3, AVX2, no AVX-512),
 * one thread, beside other jobs: a 2560 x 750 @ 750 x 750 fp32 product (BCQ's decoder on its 10 samples
 * of every next state) 44.0 ms -> 32.7 ms; a BCQ step 133 -> 113 ms. In the study's runs (session 13,
 * beside one other training job; core-seconds per run-step, sweep_attempts.jsonl): ZNSAC-BC 10.6 ms at
 * K = 3 (13.8 at K = 4 and 15.3-19.0 at K = 1 without it), TD3-BC 7.0 ms at K = 4 (8.5 at K = 5), SAC-BC
 * 12.1 ms at K = 2 (13.7) but 14.8 ms at K = 1 (14.6-16.3): the larger the products, the larger the gain.
 *
 * The sums come out in another order, so a run trained with it is not bit-equal to one trained
 * without it on the same machine (its sweep_attempts.jsonl records the preload). It is never used to
 * make datasets: those sampled from a policy would change (session 13: hopper-medium's array hash
 * f8c38c750ed6 with it, c583d4e51f7e without, e5602897183d in the manifest, from an AVX-512 Xeon).
 *
 * Build: gcc -shared -fPIC -O2 -o mkl_intel_cpu.so study/mkl_intel_cpu.c (pipeline.mkl_intel_path).
 */
int mkl_serv_intel_cpu_true(void) { return 1; }
