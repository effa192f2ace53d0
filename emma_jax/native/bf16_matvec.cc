// y = x · wᵀ for a few bfloat16 rows x (M, K) and a bfloat16 matrix w (N, K), float32 out (M, N).
//
// The decoding loop's projections at batch 1 (beam search: a row per beam). XLA:CPU's bfloat16
// kernels read such a matrix at 12-19 GB/s; this loop, four matrix rows against four input rows
// at a time with AVX512-BF16's `vdpbf16ps`, reads it at 22-27 GB/s (docs/benchmarks.md), and the
// XLA intra-op pool's other threads take chunks of matrix rows as they come free. Built on first
// use by emma_jax/native/__init__.py; x86-64 only.

#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kRowsPerChunk = 64;  // matrix rows a thread claims at a time

// 32 bfloat16 lanes of `row` from `k`, zeros past `length`.
__attribute__((target("avx512f,avx512bw"))) inline __m512i Load32(const uint16_t* row, int64_t k,
                                                                  int64_t length) {
  if (k + 32 <= length) return _mm512_loadu_si512(row + k);
  return _mm512_maskz_loadu_epi16((__mmask32{1} << (length - k)) - 1, row + k);
}

// y[0:G, n:n+R] of G input rows times R matrix rows, each matrix row read once per call.
template <int G, int R>
__attribute__((target("avx512f,avx512bw,avx512bf16"))) void Tile(const uint16_t* x, const uint16_t* w, float* y,
                                                                 int64_t n_total, int64_t k_total) {
  __m512 acc[G][R];
  for (int g = 0; g < G; ++g)
    for (int r = 0; r < R; ++r) acc[g][r] = _mm512_setzero_ps();
  for (int64_t k = 0; k < k_total; k += 32) {
    __m512bh rows[R];
    for (int r = 0; r < R; ++r) rows[r] = (__m512bh)Load32(w + r * k_total, k, k_total);
    for (int g = 0; g < G; ++g) {
      const __m512bh xs = (__m512bh)Load32(x + g * k_total, k, k_total);
      for (int r = 0; r < R; ++r) acc[g][r] = _mm512_dpbf16_ps(acc[g][r], rows[r], xs);
    }
  }
  for (int g = 0; g < G; ++g)
    for (int r = 0; r < R; ++r) y[g * n_total + r] = _mm512_reduce_add_ps(acc[g][r]);
}

using TileFn = void (*)(const uint16_t*, const uint16_t*, float*, int64_t, int64_t);
template <int G>
constexpr TileFn kTilesOf[4] = {Tile<G, 1>, Tile<G, 2>, Tile<G, 3>, Tile<G, 4>};
constexpr const TileFn* kTiles[4] = {kTilesOf<1>, kTilesOf<2>, kTilesOf<3>, kTilesOf<4>};

// Output columns [begin, end) of y (M, N): four matrix rows at a time, against the input rows in
// groups of four, so that the four matrix rows come from L1 after the first group.
void Columns(const uint16_t* x, const uint16_t* w, float* y, int64_t m_total, int64_t n_total, int64_t k_total,
             int64_t begin, int64_t end) {
  for (int64_t n = begin; n < end; n += 4) {
    const int64_t r = std::min<int64_t>(4, end - n);
    for (int64_t m = 0; m < m_total; m += 4) {
      const int64_t g = std::min<int64_t>(4, m_total - m);
      kTiles[g - 1][r - 1](x + m * k_total, w + n * k_total, y + m * n_total + n, n_total, k_total);
    }
  }
}

// Chunks of matrix rows, claimed by whichever thread comes first; `pending` counts unfinished ones.
struct Work {
  const uint16_t* x;
  const uint16_t* w;
  float* y;
  int64_t m, n, k, chunks;
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> pending;

  void Drain() {
    for (int64_t c; (c = next.fetch_add(1, std::memory_order_relaxed)) < chunks;) {
      Columns(x, w, y, m, n, k, c * kRowsPerChunk, std::min(n, (c + 1) * kRowsPerChunk));
      pending.fetch_sub(1, std::memory_order_release);
    }
  }
};

ffi::Error Bf16MatVec(ffi::ThreadPool pool, ffi::BufferR2<ffi::BF16> x, ffi::BufferR2<ffi::BF16> w,
                      ffi::ResultBufferR2<ffi::F32> y) {
  const int64_t m = x.dimensions()[0], k = x.dimensions()[1], n = w.dimensions()[0];
  if (w.dimensions()[1] != k) {
    return ffi::Error::InvalidArgument("emma_bf16_matvec: x (M, K) and w (N, K) differ in K");
  }
  auto work = std::make_shared<Work>();
  work->m = m;
  work->x = x.typed_data();
  work->w = w.typed_data();
  work->y = y->typed_data();
  work->n = n;
  work->k = k;
  work->chunks = (n + kRowsPerChunk - 1) / kRowsPerChunk;
  work->pending.store(work->chunks, std::memory_order_relaxed);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->chunks) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work->Drain(); });
  work->Drain();  // a helper that starts late finds nothing left, so this thread never waits on a start
  while (work->pending.load(std::memory_order_acquire) > 0) _mm_pause();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmmaBf16MatVec, Bf16MatVec,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::BufferR2<ffi::BF16>>()
                                  .Arg<ffi::BufferR2<ffi::BF16>>()
                                  .Ret<ffi::BufferR2<ffi::F32>>());

extern "C" int EmmaCpuHasAvx512Bf16() {
  return __builtin_cpu_supports("avx512bf16") && __builtin_cpu_supports("avx512bw");
}
