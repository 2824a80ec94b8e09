#!/usr/bin/env bash
# Reproduces the planning-step benchmarks (docs/performance.md): "learned models" (NVIDIA H100 and H200,
# 2026-12-25; H200 and H100, 2026-12-16): the paper's deterministic networks of cartpole-swingup and walker-walk
# at B = 1, 16, 64 environments, the Warp planner against torch (OUT_DIR/bench), other tilings of the fused
# rollout and of its register GEMM (bench_tilings), walker's stochastic network (bench_stoch; from these three
# python -m warpmb.tiling_table writes the GPU's table),
# TF32 (bench_tf32) and the A/Bs of its build: cuBLASDx instead of the scalar GEMM for fp32
# (bench_mathdx), whole-chunk weight staging (bench_stage0), Warp's own CUDA output instead of cubins
# (bench_auto); and "true model" (NVIDIA H100, 2026-12-13): mujoco-warp on every task at B = 5
# (bench_true_model). Beside them: mixed precision, fp16 and bf16 matmul inputs with fp32 accumulation
# in the Warp rollout and in torch alike, with fp32 in the same run (bench_mixed; B = 64 alone took 7.7 min on
# an H200, 2026-12-25, most of it compiling cuBLASDx), and the true model's
# GPU peers on walker-walk and humanoid-stand at B = 1, 16, 64: mujoco-warp against MJX (true/mjx; needs
# pip install -e ".[peers]" "jax[cuda12]", else skipped with a notice) and C MuJoCo on 16 threads
# (bench_true_peers; NVIDIA H200, 2026-12-24, without MJX: 4.7 min; with MJX walker-walk alone took about
# 4.5 min on an H100, 2026-12-25, and humanoid-stand alone 9.3 min there with --repeats 3). Each folder holds bench.json and
# bench.md. About 15 minutes on one H100 or H200 before the last two (mixed not timed yet), most of it
# compiling (torch.compile's shapes, each tiling and build of the fused rollout). Run it on a quiet GPU:
# nothing else should share it while it times.
#   bash scripts/bench.sh OUT_DIR [PART ...]     # PART: learned tilings stoch tf32 mathdx stage0 auto true
#                                                # mixed peers (default: every part, in this order)
set -euo pipefail
all=(learned tilings stoch tf32 mathdx stage0 auto true mixed peers)
usage="usage: bash scripts/bench.sh OUT_DIR [PART ...]  (PART: ${all[*]})"
dir=${1:?$usage}
shift
parts=("$@")
[ ${#parts[@]} -gt 0 ] || parts=("${all[@]}")
for p in "${parts[@]}"; do
  case " ${all[*]} " in *" $p "*) ;; *) echo "$usage" >&2; echo "part $p is not known; allowed: ${all[*]}" >&2; exit 2 ;; esac
done
tasks=(cartpole-swingup walker-walk)
bench=(python -m warpmb.bench --device cuda --tasks "${tasks[@]}" --envs 1 16 64)

for p in "${parts[@]}"; do
  case $p in
    learned) "${bench[@]}" --impls learned/warp-graph learned/torch-compile learned/torch-graph learned/torch-eager \
               --out "$dir/bench" ;;
    tilings) "${bench[@]}" --tiling 8,32,256 8,32,512 32,32,256 8,32,256,register 16,32,256,register 48,32,256,register \
               64,32,256,register 64,64,256,register --impls learned/warp-graph --out "$dir/bench_tilings" ;;
    stoch) python -m warpmb.bench --device cuda --tasks walker-walk --envs 1 16 64 --models stoch \
             --tiling auto 8,32,256,register 16,32,256,register 32,32,256,register 32,16,256,register \
             --impls learned/warp-graph learned/torch-graph --out "$dir/bench_stoch" ;;
    tf32) "${bench[@]}" --precision tf32 --impls learned/warp-graph learned/torch-compile learned/torch-graph \
            --out "$dir/bench_tf32" ;;
    mathdx) WARPMB_GEMM=mathdx "${bench[@]}" --impls learned/warp-graph --out "$dir/bench_mathdx" ;;
    stage0) WARPMB_STAGE_ROWS=0 "${bench[@]}" --impls learned/warp-graph --out "$dir/bench_stage0" ;;
    auto) WARPMB_CUDA_OUTPUT=auto "${bench[@]}" --impls learned/warp-graph --out "$dir/bench_auto" ;;
    true) python -m warpmb.bench --device cuda --envs 5 --repeats 5 --impls true/mujoco-warp --out "$dir/bench_true_model" ;;
    mixed) "${bench[@]}" --precision fp32 fp16 bf16 --impls learned/warp-graph learned/torch-compile learned/torch-graph \
             --out "$dir/bench_mixed" ;;
    peers) python -m warpmb.bench --device cuda --tasks walker-walk humanoid-stand --envs 1 16 64 --repeats 5 \
             --impls true/mujoco-warp true/mjx true/mujoco-c --threads 16 --out "$dir/bench_true_peers" ;;
  esac
done
