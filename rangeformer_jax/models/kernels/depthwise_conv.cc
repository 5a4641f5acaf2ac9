// Kernel gradient of a stride-1, zero-'same'-padded depthwise convolution, as an XLA FFI
// custom call for the CPU (see rangeformer_jax/models/cpu_kernels.py). p = k / 2, k odd.
//
//   dkernel[i, j, c] = sum_{b, h, w} x[b, h + i - p, w + j - p, c] * dy[b, h, w, c]
//
// x, dy: [B, H, W, C] float32 (channels minor); dkernel: [k, k, C] float32. One pass over
// x and dy, with a block of kLanes channels' k*k sums in registers across each row, split by
// rows over XLA's intra-op threads. XLA's own forms copy each shifted window out before
// reducing it or dispatch many small reductions.
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {
constexpr int64_t kLanes = 16;
// Multiply-adds below which a part is not worth a task on another thread.
constexpr int64_t kMinWorkPerPart = int64_t{1} << 22;
typedef float Vec __attribute__((vector_size(kLanes * sizeof(float))));
inline Vec Load(const float* p) {
  Vec v;
  __builtin_memcpy(&v, p, sizeof(v));
  return v;
}
inline void Store(float* p, Vec v) { __builtin_memcpy(p, &v, sizeof(v)); }

// Runs fn(part) for part in [0, parts) on this thread and on tasks of XLA's intra-op pool.
// Parts are claimed through an atomic counter; the caller only waits for parts another
// thread has claimed (and so is running): a task that starts late finds nothing left, so a
// busy pool cannot deadlock it.
template <typename Fn>
void ParallelParts(ffi::ThreadPool& pool, int64_t parts, Fn fn) {
  struct Shared {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
  };
  auto shared = std::make_shared<Shared>();
  auto work = [shared, parts, fn]() {
    for (int64_t t; (t = shared->next.fetch_add(1)) < parts;) {
      fn(t);
      shared->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t t = 1; t < parts; ++t) pool.Schedule(decltype(work)(work));
  work();
  while (shared->done.load(std::memory_order_acquire) < parts) std::this_thread::yield();
}

int64_t NumParts(ffi::ThreadPool& pool, int64_t rows, int64_t work) {
  const int64_t threads = std::max<int64_t>(1, pool.num_threads());
  return std::max<int64_t>(1, std::min({threads, rows, work / kMinWorkPerPart}));
}

// One output row and channels [c0, c0 + kLanes): writes the K*K sums over w to
// row[(i * K + j) * C + c0 ...]. Rows of x outside the image point at a zero row.
template <int K>
inline void RowBlock(const float* const* xrows, const float* drow, int64_t W, int64_t C,
                     int64_t c0, float* row) {
  constexpr int P = K / 2;
  Vec a[K * K];
  for (int n = 0; n < K * K; ++n) a[n] = Vec{};
  auto add = [&](int64_t w, bool check) {
    const Vec dv = Load(drow + w * C + c0);
    for (int i = 0; i < K; ++i) {
      for (int j = 0; j < K; ++j) {
        const int64_t ww = w + j - P;
        if (check && (ww < 0 || ww >= W)) continue;
        a[i * K + j] += Load(xrows[i] + ww * C + c0) * dv;
      }
    }
  };
  for (int64_t w = 0; w < W; ++w) {
    if (w < P || w >= W - P) {
      add(w, true);
    } else {
      for (; w < W - P; ++w) add(w, false);
      --w;
    }
  }
  for (int n = 0; n < K * K; ++n) Store(row + n * C + c0, a[n]);
}

// Adds the sums of rows [r0, r1) of the flattened (b, h) rows to total [K * K * C]: per row
// in float, across rows in double.
template <int K>
void Accumulate(const float* xs, const float* ds, int64_t H, int64_t W, int64_t C, int64_t r0,
                int64_t r1, double* total) {
  constexpr int P = K / 2;
  const std::vector<float> zero(W * C, 0.0f);
  std::vector<float> row(K * K * C);
  for (int64_t r = r0; r < r1; ++r) {
    const int64_t b = r / H, h = r % H;
    const float* drow = ds + r * W * C;
    const float* xrows[K];
    for (int i = 0; i < K; ++i) {
      const int64_t hh = h + i - P;
      xrows[i] = (hh < 0 || hh >= H) ? zero.data() : xs + (b * H + hh) * W * C;
    }
    int64_t c0 = 0;
    for (; c0 + kLanes <= C; c0 += kLanes) RowBlock<K>(xrows, drow, W, C, c0, row.data());
    for (; c0 < C; ++c0) {  // channel tail (C not a multiple of kLanes)
      for (int n = 0; n < K * K; ++n) row[n * C + c0] = 0.0f;
      for (int64_t w = 0; w < W; ++w) {
        const float d = drow[w * C + c0];
        for (int i = 0; i < K; ++i) {
          for (int j = 0; j < K; ++j) {
            const int64_t ww = w + j - P;
            if (ww >= 0 && ww < W) row[(i * K + j) * C + c0] += xrows[i][ww * C + c0] * d;
          }
        }
      }
    }
    for (int64_t n = 0; n < K * K * C; ++n) total[n] += row[n];
  }
}

ffi::Error DwconvDkernel(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x,
                         ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dk, int64_t k) {
  auto xd = x.dimensions();
  auto dd = dy.dimensions();
  if (xd.size() != 4 || dd.size() != 4) {
    return ffi::Error::InvalidArgument("dwconv_dkernel: x and dy must be rank 4");
  }
  for (int a = 0; a < 4; ++a) {
    if (xd[a] != dd[a]) {
      return ffi::Error::InvalidArgument("dwconv_dkernel: x and dy shapes differ");
    }
  }
  const int64_t B = xd[0], H = xd[1], W = xd[2], C = xd[3];
  auto od = dk->dimensions();
  if (od.size() != 3 || od[0] != k || od[1] != k || od[2] != C) {
    return ffi::Error::InvalidArgument("dwconv_dkernel: output must be [k, k, C]");
  }
  if (k != 1 && k != 3 && k != 5 && k != 7) {
    return ffi::Error::InvalidArgument("dwconv_dkernel: k must be 1, 3, 5 or 7");
  }
  // Rows (b, h) are split into parts, each with its own double totals.
  const int64_t rows = B * H;
  const int64_t parts = NumParts(pool, rows, rows * W * C * k * k);
  std::vector<std::vector<double>> totals(parts, std::vector<double>(k * k * C, 0.0));
  const float* xs = x.typed_data();
  const float* ds = dy.typed_data();
  std::vector<double>* tp = totals.data();
  ParallelParts(pool, parts, [=](int64_t t) {
    const int64_t r0 = rows * t / parts, r1 = rows * (t + 1) / parts;
    double* total = tp[t].data();
    switch (k) {
      case 1: Accumulate<1>(xs, ds, H, W, C, r0, r1, total); break;
      case 3: Accumulate<3>(xs, ds, H, W, C, r0, r1, total); break;
      case 5: Accumulate<5>(xs, ds, H, W, C, r0, r1, total); break;
      default: Accumulate<7>(xs, ds, H, W, C, r0, r1, total); break;
    }
  });
  for (int64_t t = 1; t < parts; ++t) {
    for (int64_t n = 0; n < k * k * C; ++n) totals[0][n] += totals[t][n];
  }
  float* out = dk->typed_data();
  for (int64_t n = 0; n < k * k * C; ++n) out[n] = static_cast<float>(totals[0][n]);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RangeformerDwconvDkernel, DwconvDkernel,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("k"));
