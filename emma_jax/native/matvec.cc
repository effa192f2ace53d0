// Few-row matrix products for the decoding loop, y (M, N) = x (M, K) · wᵀ for a matrix w (N, K):
//
// - EmmaBf16MatVec: x and w bfloat16, y float32. XLA:CPU's bfloat16 kernels read such a matrix at
//   12-19 GB/s; four matrix rows against four input rows at a time with AVX512-BF16's `vdpbf16ps`
//   read it at 22-27 GB/s (docs/benchmarks.md).
// - EmmaInt8MatVec: x float32, w int8 with a float32 scale per matrix row, y = (x · wᵀ) · scale.
//   Half the bytes of bfloat16; x is rounded to int16 per row and multiplied with AVX512-VNNI.
//
// The batch-1 (or beam) case: M is a few rows. The XLA intra-op pool's threads take chunks of
// matrix rows as they come free. Built on first use by emma_jax/native/__init__.py; x86-64 only.

#include <immintrin.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <memory>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kRowsPerChunk = 64;  // matrix rows a thread claims at a time
constexpr int kMatrixRowsPerTile = 4;

// --- bfloat16 x bfloat16 -----------------------------------------------------------------------

// 32 bfloat16 lanes of `row` from `k`, zeros past `length`.
__attribute__((target("avx512f,avx512bw"))) inline __m512i Load32(const uint16_t* row, int64_t k,
                                                                  int64_t length) {
  if (k + 32 <= length) return _mm512_loadu_si512(row + k);
  return _mm512_maskz_loadu_epi16((__mmask32{1} << (length - k)) - 1, row + k);
}

// y[0:G, n:n+R] of G input rows times R matrix rows, each matrix row read once per call.
template <int G, int R>
__attribute__((target("avx512f,avx512bw,avx512bf16"))) void Bf16Tile(const uint16_t* x, const uint16_t* w,
                                                                     const float*, const float*, float* y,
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

// --- float32 x int8 ----------------------------------------------------------------------------
//
// Each input row is rounded to int16 with a scale of its own (max |x| / 32767: finer than
// bfloat16's 8 bits for all but the row's smallest entries), so that `vpdpwssd` multiplies 32
// int16 pairs per instruction; an int8 matrix row needs one sign extension per 32 entries.

constexpr int64_t kInt32SafeLength = 8192;  // a lane sums K/16 products of at most 32767 * 127: < 2^31

// 32 int16 lanes sign-extended from int8 `row` at `k`, zeros past `length`.
__attribute__((target("avx512f,avx512bw,avx512vl"))) inline __m512i LoadInt8(const int8_t* row, int64_t k,
                                                                             int64_t length) {
  const __m256i bytes = k + 32 <= length ? _mm256_loadu_si256(reinterpret_cast<const __m256i*>(row + k))
                                         : _mm256_maskz_loadu_epi8((__mmask32{1} << (length - k)) - 1, row + k);
  return _mm512_cvtepi8_epi16(bytes);
}

// y[0:G, n:n+R] = (int16 rows x · int8 rows w) · x_scale[g] · w_scale[r], summed exactly in int32
// over spans of K short enough not to overflow, and across spans in float32 (in y).
template <int G, int R>
__attribute__((target("avx512f,avx512bw,avx512vl,avx512vnni"))) void Int8Tile(
    const uint16_t* x, const int8_t* w, const float* x_scale, const float* w_scale, float* y, int64_t n_total,
    int64_t k_total) {
  for (int g = 0; g < G; ++g)
    for (int r = 0; r < R; ++r) y[g * n_total + r] = 0.0f;
  for (int64_t span = 0; span < k_total; span += kInt32SafeLength) {
    const int64_t span_end = std::min(k_total, span + kInt32SafeLength);
    __m512i acc[G][R];
    for (int g = 0; g < G; ++g)
      for (int r = 0; r < R; ++r) acc[g][r] = _mm512_setzero_si512();
    for (int64_t k = span; k < span_end; k += 32) {
      __m512i rows[R];
      for (int r = 0; r < R; ++r) rows[r] = LoadInt8(w + r * k_total, k, span_end);
      for (int g = 0; g < G; ++g) {
        const __m512i xs = Load32(x + g * k_total, k, span_end);
        for (int r = 0; r < R; ++r) acc[g][r] = _mm512_dpwssd_epi32(acc[g][r], rows[r], xs);
      }
    }
    for (int g = 0; g < G; ++g)
      for (int r = 0; r < R; ++r) {
        const float sum = _mm512_reduce_add_ps(_mm512_cvtepi32_ps(acc[g][r]));  // 16 lanes may overflow int32
        y[g * n_total + r] += sum * x_scale[g] * w_scale[r];
      }
  }
}

// x (M, K) rounded to int16 row by row into `rounded`; returns each row's scale (0 for a zero row,
// NaN for a row with a NaN or an infinity, whose products then come out NaN as in float arithmetic).
std::vector<float> RoundRowsToInt16(const float* x, int64_t m, int64_t k, std::vector<uint16_t>& rounded) {
  std::vector<float> scales(m);
  rounded.resize(m * k);
  for (int64_t i = 0; i < m; ++i) {
    float largest = 0.0f;
    bool finite = true;
    for (int64_t j = 0; j < k; ++j) {
      largest = std::max(largest, std::fabs(x[i * k + j]));
      finite = finite && std::isfinite(x[i * k + j]);
    }
    scales[i] = finite ? largest / 32767.0f : std::nanf("");
    const float inverse = finite && largest > 0.0f ? 32767.0f / largest : 0.0f;
    for (int64_t j = 0; j < k; ++j) {
      rounded[i * k + j] = static_cast<uint16_t>(static_cast<int16_t>(std::nearbyint(x[i * k + j] * inverse)));
    }
  }
  return scales;
}

// --- shared: tiles over column ranges, column ranges over threads --------------------------------

// Kernel<G, R>::Run for G in [1, Kernel::kInputRows] and R in [1, kMatrixRowsPerTile], chosen at
// run time: output columns [begin, end) of y (M, N), R matrix rows at a time against the input
// rows in groups of G, so that the R matrix rows come from L1 after the first group.
template <typename W, template <int, int> class Kernel>
struct Tiles {
  using Fn = void (*)(const uint16_t*, const W*, const float*, const float*, float*, int64_t, int64_t);
  static constexpr int kInputRows = Kernel<1, 1>::kInputRows;

  template <int G, int... R>
  static constexpr std::array<Fn, kMatrixRowsPerTile> Row(std::integer_sequence<int, R...>) {
    return {Kernel<G, R + 1>::Run...};
  }
  template <int... G>
  static constexpr std::array<std::array<Fn, kMatrixRowsPerTile>, kInputRows> Table(std::integer_sequence<int, G...>) {
    return {Row<G + 1>(std::make_integer_sequence<int, kMatrixRowsPerTile>())...};
  }
  static constexpr auto kTable = Table(std::make_integer_sequence<int, kInputRows>());

  static void Columns(const uint16_t* x, const W* w, const float* x_scale, const float* w_scale, float* y,
                      int64_t m_total, int64_t n_total, int64_t k_total, int64_t begin, int64_t end) {
    for (int64_t n = begin; n < end; n += kMatrixRowsPerTile) {
      const int64_t r = std::min<int64_t>(kMatrixRowsPerTile, end - n);
      for (int64_t m = 0; m < m_total; m += kInputRows) {
        const int64_t g = std::min<int64_t>(kInputRows, m_total - m);
        kTable[g - 1][r - 1](x + m * k_total, w + n * k_total, x_scale + m, w_scale + n, y + m * n_total + n,
                             n_total, k_total);
      }
    }
  }
};

template <int G, int R>
struct Bf16Kernel {
  static constexpr int kInputRows = 4;
  static constexpr auto Run = Bf16Tile<G, R>;
};

template <int G, int R>
struct Int8Kernel {
  static constexpr int kInputRows = 6;  // a sign-extended matrix row serves six input rows
  static constexpr auto Run = Int8Tile<G, R>;
};

// Runs `columns(begin, end)` over chunks of `n` matrix rows on this thread and the pool's others.
template <typename Columns>
void ParallelOverMatrixRows(ffi::ThreadPool pool, int64_t n, Columns columns) {
  struct Work {
    Work(Columns columns, int64_t n)
        : columns(columns), n(n), chunks((n + kRowsPerChunk - 1) / kRowsPerChunk), pending(chunks) {}

    void Drain() {
      for (int64_t c; (c = next.fetch_add(1, std::memory_order_relaxed)) < chunks;) {
        columns(c * kRowsPerChunk, std::min(n, (c + 1) * kRowsPerChunk));
        pending.fetch_sub(1, std::memory_order_release);
      }
    }

    const Columns columns;
    const int64_t n, chunks;
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> pending;  // chunks not yet finished
  };
  auto work = std::make_shared<Work>(columns, n);
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), work->chunks) - 1;
  for (int64_t i = 0; i < helpers; ++i) pool.Schedule([work] { work->Drain(); });
  work->Drain();  // a helper that starts late finds nothing left, so this thread never waits on a start
  while (work->pending.load(std::memory_order_acquire) > 0) _mm_pause();
}

ffi::Error Bf16MatVec(ffi::ThreadPool pool, ffi::BufferR2<ffi::BF16> x, ffi::BufferR2<ffi::BF16> w,
                      ffi::ResultBufferR2<ffi::F32> y) {
  const int64_t m = x.dimensions()[0], k = x.dimensions()[1], n = w.dimensions()[0];
  if (w.dimensions()[1] != k) {
    return ffi::Error::InvalidArgument("emma_bf16_matvec: x (M, K) and w (N, K) differ in K");
  }
  const auto* xs = reinterpret_cast<const uint16_t*>(x.typed_data());
  const auto* ws = reinterpret_cast<const uint16_t*>(w.typed_data());
  float* ys = y->typed_data();
  ParallelOverMatrixRows(pool, n, [=](int64_t begin, int64_t end) {
    Tiles<uint16_t, Bf16Kernel>::Columns(xs, ws, nullptr, nullptr, ys, m, n, k, begin, end);
  });
  return ffi::Error::Success();
}

ffi::Error Int8MatVec(ffi::ThreadPool pool, ffi::BufferR2<ffi::F32> x, ffi::BufferR2<ffi::S8> w,
                      ffi::BufferR1<ffi::F32> scale, ffi::ResultBufferR2<ffi::F32> y) {
  const int64_t m = x.dimensions()[0], k = x.dimensions()[1], n = w.dimensions()[0];
  if (w.dimensions()[1] != k || scale.dimensions()[0] != n) {
    return ffi::Error::InvalidArgument("emma_int8_matvec: expected x (M, K), w (N, K) and scale (N)");
  }
  std::vector<uint16_t> rounded;
  const std::vector<float> x_scales = RoundRowsToInt16(x.typed_data(), m, k, rounded);
  const uint16_t* xs = rounded.data();
  const float* x_scale = x_scales.data();
  const int8_t* ws = w.typed_data();
  const float* w_scale = scale.typed_data();
  float* ys = y->typed_data();
  ParallelOverMatrixRows(pool, n, [=](int64_t begin, int64_t end) {
    Tiles<int8_t, Int8Kernel>::Columns(xs, ws, x_scale, w_scale, ys, m, n, k, begin, end);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmmaBf16MatVec, Bf16MatVec,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::BufferR2<ffi::BF16>>()
                                  .Arg<ffi::BufferR2<ffi::BF16>>()
                                  .Ret<ffi::BufferR2<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(EmmaInt8MatVec, Int8MatVec,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::BufferR2<ffi::F32>>()
                                  .Arg<ffi::BufferR2<ffi::S8>>()
                                  .Arg<ffi::BufferR1<ffi::F32>>()
                                  .Ret<ffi::BufferR2<ffi::F32>>());

extern "C" int EmmaCpuHasAvx512Bf16() {
  return __builtin_cpu_supports("avx512bf16") && __builtin_cpu_supports("avx512bw");
}

extern "C" int EmmaCpuHasAvx512Vnni() {
  return __builtin_cpu_supports("avx512bw") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512vnni");
}
