// CUDA kernels of the fused epipolar cross-attention layer (paper §3.2; docs/design.md, "The fused
// op and its backends"). Reference: depthformer.ops.reference.epipolar_cross_attention_reference;
// these kernels compute its attention core, the host (depthformer/ops/cuda_backend.py and
// epipolar_attention_ops.cpp) the dense projections around it, exactly as for the Triton kernels.
//
// Maths (per target pixel; h head, i candidate, m_i validity). The host folds the key projection
// and the LayerNorm gain into q̃_h = γ ⊙ W_k,hᵀ q_h / √C_h and the key bias into c_h, so the logit
// is ℓ_{h,i} = q̃_h·x̂_i + c_h with x̂_i = (X_i − μ_i) / σ_i. The forward produces
// s_h = Σ_i α_{h,i} x̂_i (B, P, H, C), lse_h (B, P, H) (+inf without a valid candidate) and, when
// asked, attn_i = (1/H) Σ_h α_{h,i} and logits_i = m_i Σ_h ℓ_{h,i} (B, P, D). The backward
// recomputes the candidates and α from lse and returns dq̃, dc and the candidates' gradient.
//
// Work split: one block of kThreads threads per (sample, pixel) row; a block never holds more than
// its pixel's state, O(H·C + H·D) in shared memory, so no P·D·C tensor exists. Each kernel first
// projects every bin (its four taps, or the volume's flag) and compacts the valid bins into an
// ordered list, so the sweeps below walk only those. It then makes two sweeps over the bins:
//  1. statistics: groups of kLanesPerBin lanes per bin, each lane a float4 of channels every
//     4·kLanesPerBin channels, accumulate the raw sums Σ y, Σ y² (y = X − X[0], a shift for a
//     stable variance) and Σ y q̃_h (and Σ y ds_h in the backward), reduced over the group by
//     shuffles. Since x̂ = (y − ȳ)/σ, q̃_h·x̂ = (Σ y q̃_h − ȳ Σ q̃_h)/σ: one pass gives the moments
//     and every head's logit. In bf16 (up to NQ·NH = 16 matrix rows) each group takes two bins at
//     once, so that every 16-byte read of q̃ (ds) from shared memory serves both. Between the
//     sweeps the softmax (one warp per head) runs over the logits kept in shared memory.
//  2. accumulation: regather each valid bin and accumulate s_h (forward), or dq̃_h and the
//     candidate gradient (backward). The bins' gathers are coalesced over the channels
//     (channels-last map).
//     - fp32: one thread per channel walks all the valid bins in order.
//     - bf16: a scalar bf16 load would move half the bytes of an fp32 one for the same
//       instructions, so each lane owns kFwdVec (forward, 8-byte loads) or kBwdVec (backward,
//       4-byte loads, as it holds three per-head values per channel) consecutive channels of a
//       32-lane chunk, converted to fp32 for the maths. A chunk needs a single warp, so the warps
//       split the bins (forward: every kWarps-th; backward: contiguous quarters) and their
//       partial sums over the bins meet in a fixed order (sum_over_warps): deterministic.
//     In the backward, consecutive bins that share all four bilinear taps (far bins often do) add
//     their context gradients in registers and issue one set of fp32 atomics (float2 in bf16).
//
// Bilinear taps follow grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False) at
// the pixel coordinates (u', v') = x'[:2] / max(x'[2], 1e-3) (correctly rounded division): corner
// (⌊u'⌋, ⌊v'⌋), weights (x0 + 1 − u', u' − x0) per axis, a tap outside the map weighs 0.
#include "epipolar_attention.h"

#include <cuda_bf16.h>

#include <cmath>
#include <type_traits>

namespace depthformer {
namespace {

constexpr int kWarps = kThreads / 32;
constexpr int kLanesPerBin = 4;                      // lanes that share one bin in sweep 1
constexpr int kBinsPerSweep = kThreads / kLanesPerBin;
constexpr int kVec = 4;                              // channels per lane per load (C % 4 == 0)
constexpr int kFwdVec = 4;  // bf16 sweep 2: consecutive channels per lane, forward (8-byte loads)
constexpr float kInf = INFINITY;
static_assert(kFwdVec == kVec, "the bf16 forward reuses gather4");

__device__ __forceinline__ float warp_sum(float v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

__device__ __forceinline__ float warp_max(float v) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
}

__device__ __forceinline__ float group_sum(float v) {  // over the kLanesPerBin lanes of a bin
#pragma unroll
  for (int o = 1; o < kLanesPerBin; o <<= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
  return v;
}

__device__ __forceinline__ float load1(const float* p) { return *p; }

__device__ __forceinline__ void load4(const float* p, float v[kVec]) {
  const float4 q = *reinterpret_cast<const float4*>(p);
  v[0] = q.x; v[1] = q.y; v[2] = q.z; v[3] = q.w;
}

__device__ __forceinline__ void load4(const __nv_bfloat16* p, float v[kVec]) {
  const uint2 raw = *reinterpret_cast<const uint2*>(p);
  const float2 a = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&raw.x));
  const float2 b = __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(&raw.y));
  v[0] = a.x; v[1] = a.y; v[2] = b.x; v[3] = b.y;
}

__device__ __forceinline__ float2 load2(const __nv_bfloat16* p) {
  return __bfloat1622float2(*reinterpret_cast<const __nv_bfloat162*>(p));
}

__device__ __forceinline__ void store1(float* p, float v) { *p = v; }

// The four taps of one candidate: pixel indices in its sample's (h, w) map (−1: outside or
// invalid) and weights (0 there), order (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1).
struct Taps {
  int idx[4];
  float wt[4];
};

// Projection of bin d of pixel p (reference: epipolar_coordinates, evaluated in its order).
__device__ bool project_taps(const Candidates& cand, int b, int p, int d, int D, Taps& taps) {
  const float* g = cand.geometry + 30 * b;
  const float u = static_cast<float>(p % cand.w);
  const float v = static_cast<float>(p / cand.w);
  const float ray_x = g[0] * u + g[1] * v + g[2];
  const float ray_y = g[3] * u + g[4] * v + g[5];
  const float ray_z = g[6] * u + g[7] * v + g[8];
  const float depth = cand.depth_bins[static_cast<int64_t>(b) * D + d];
  const float px = ray_x * depth, py = ray_y * depth, pz = ray_z * depth;
  const float cx = g[9] * px + g[10] * py + g[11] * pz + g[12];
  const float cy = g[13] * px + g[14] * py + g[15] * pz + g[16];
  const float cz = g[17] * px + g[18] * py + g[19] * pz + g[20];
  const float fx = g[21] * cx + g[22] * cy + g[23] * cz;
  const float fy = g[24] * cx + g[25] * cy + g[26] * cz;
  const float fz = g[27] * cx + g[28] * cy + g[29] * cz;
  const float z_safe = fmaxf(fz, cand.min_depth);
  const float uc = __fdiv_rn(fx, z_safe);
  const float vc = __fdiv_rn(fy, z_safe);
  const bool valid = fz > cand.min_depth && uc >= cand.lo && uc <= cand.u_hi && vc >= cand.lo && vc <= cand.v_hi;
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    taps.idx[k] = -1;
    taps.wt[k] = 0.0f;
  }
  if (!valid) return false;
  const float x0f = floorf(uc), y0f = floorf(vc);
  const int x0 = static_cast<int>(x0f), y0 = static_cast<int>(y0f);
  const float ax[2] = {(x0f + 1.0f) - uc, uc - x0f};
  const float ay[2] = {(y0f + 1.0f) - vc, vc - y0f};
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    const int x = x0 + (k & 1), y = y0 + (k >> 1);
    if (x >= 0 && x < cand.w && y >= 0 && y < cand.h) {
      taps.idx[k] = y * cand.w + x;
      taps.wt[k] = ay[k >> 1] * ax[k & 1];
    }
  }
  return true;
}

// Shared-memory view of a bin's taps (source) and validity, and the valid bins in increasing
// order (list[0 .. count)), so that the sweeps skip the others without a test per bin.
struct BinTable {
  int* idx;    // (D, 4), 16-byte aligned
  float* wt;   // (D, 4), 16-byte aligned
  int* valid;  // (D,)
  int* list;   // (D,)
};

// The taps of bin d from the table, two 16-byte reads.
__device__ __forceinline__ Taps bin_taps(const BinTable& bins, int d) {
  const int4 i = *reinterpret_cast<const int4*>(bins.idx + 4 * d);
  const float4 w = *reinterpret_cast<const float4*>(bins.wt + 4 * d);
  Taps t;
  t.idx[0] = i.x; t.idx[1] = i.y; t.idx[2] = i.z; t.idx[3] = i.w;
  t.wt[0] = w.x; t.wt[1] = w.y; t.wt[2] = w.z; t.wt[3] = w.w;
  return t;
}

// The valid bins of the table into bins.list, in increasing order, and their number into *count;
// called by one whole warp (after fill_bins and a barrier).
__device__ void compact_bins(const BinTable& bins, int D, int* count) {
  const int lane = threadIdx.x & 31;
  int n = 0;
  for (int d0 = 0; d0 < D; d0 += 32) {
    const int d = d0 + lane;
    const bool v = d < D && bins.valid[d] != 0;
    const unsigned ballot = __ballot_sync(0xffffffffu, v);
    if (v) bins.list[n + __popc(ballot & ((1u << lane) - 1u))] = d;
    n += __popc(ballot);
  }
  if (lane == 0) *count = n;
}

// Fill the bin table of row (b, p): projections (source) or the volume's flags.
__device__ void fill_bins(const Candidates& cand, int b, int p, int D, BinTable bins) {
  for (int d = threadIdx.x; d < D; d += kThreads) {
    if (cand.source) {
      Taps taps;
      bins.valid[d] = project_taps(cand, b, p, d, D, taps) ? 1 : 0;
#pragma unroll
      for (int k = 0; k < 4; ++k) {
        bins.idx[4 * d + k] = taps.idx[k];
        bins.wt[4 * d + k] = taps.wt[k];
      }
    } else {
      bins.valid[d] = cand.valid[b * cand.sv_b + p * cand.sv_p + d * cand.sv_d] ? 1 : 0;
    }
  }
}

// Pointer to channel 0 of candidate d of row (b, p) in a volume.
template <typename T>
__device__ __forceinline__ const T* volume_row(const Candidates& cand, int b, int p, int d) {
  return static_cast<const T*>(cand.x) + b * cand.sx_b + p * cand.sx_p + d * cand.sx_d;
}

// Four channels c..c+3 of candidate d (bilinear for a source; summation order of the Triton
// kernels' gather: w00 v00 + w01 v01 + w10 v10 + w11 v11).
template <typename T, bool SOURCE>
__device__ __forceinline__ void gather4(const Candidates& cand, const Taps& taps, int b, int p, int d, int C, int c,
                                        float out[kVec]) {
  if (SOURCE) {
    const T* map = static_cast<const T*>(cand.context) + static_cast<int64_t>(b) * cand.h * cand.w * C;
#pragma unroll
    for (int j = 0; j < kVec; ++j) out[j] = 0.0f;
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      const int idx = taps.idx[k];
      if (idx >= 0) {
        float v[kVec];
        load4(map + static_cast<int64_t>(idx) * C + c, v);
        const float wt = taps.wt[k];
#pragma unroll
        for (int j = 0; j < kVec; ++j) out[j] = fmaf(wt, v[j], out[j]);
      }
    }
  } else {
    load4(volume_row<T>(cand, b, p, d) + c, out);
  }
}

// One channel c of candidate d (same arithmetic as gather4).
template <typename T, bool SOURCE>
__device__ __forceinline__ float gather1(const Candidates& cand, const BinTable& bins, int b, int p, int d, int C,
                                         int c) {
  if (SOURCE) {
    const T* map = static_cast<const T*>(cand.context) + static_cast<int64_t>(b) * cand.h * cand.w * C;
    float out = 0.0f;
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      const int idx = bins.idx[4 * d + k];
      if (idx >= 0) out = fmaf(bins.wt[4 * d + k], load1(map + static_cast<int64_t>(idx) * C + c), out);
    }
    return out;
  }
  return load1(volume_row<T>(cand, b, p, d) + c);
}

// Two channels c, c + 1 of candidate d in bf16 storage (same arithmetic as gather1).
template <bool SOURCE>
__device__ __forceinline__ float2 gather2(const Candidates& cand, const Taps& taps, int b, int p, int d, int C, int c) {
  if (SOURCE) {
    const __nv_bfloat16* map =
        static_cast<const __nv_bfloat16*>(cand.context) + static_cast<int64_t>(b) * cand.h * cand.w * C;
    float2 out = make_float2(0.0f, 0.0f);
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      const int idx = taps.idx[k];
      if (idx >= 0) {
        const float2 v = load2(map + static_cast<int64_t>(idx) * C + c);
        out.x = fmaf(taps.wt[k], v.x, out.x);
        out.y = fmaf(taps.wt[k], v.y, out.y);
      }
    }
    return out;
  }
  return load2(volume_row<__nv_bfloat16>(cand, b, p, d) + c);
}

// Moments of NB candidates d[n] over the C channels, by the kLanesPerBin lanes of their group
// (`sub` the lane's index in it; every lane of the warp calls this, active[n] false for padding):
// mean and rstd of X, and for each of the NQ (H, C) matrices `mats` in shared memory the products
// mats_h·x̂ (the shift cancels in them). The result is the same in every lane of the group. With
// NB > 1 each 16-byte read of a matrix row serves NB candidates, dividing the sweep's
// shared-memory traffic (H·C·4 bytes per candidate and matrix) by NB; each candidate's sums run in
// the same order as with NB = 1.
// The valid bins sweep 1 gives this thread in the group of sweep steps from list position j0:
// NB bins, kBinsPerSweep apart; bins past the nv valid ones are inactive (d = 0, never read).
template <int NB>
__device__ __forceinline__ void pick_bins(const BinTable& bins, int nv, int j0, int tid, int (&d)[NB],
                                          bool (&active)[NB]) {
#pragma unroll
  for (int n = 0; n < NB; ++n) {
    const int j = j0 + n * kBinsPerSweep + tid / kLanesPerBin;
    active[n] = j < nv;
    d[n] = active[n] ? bins.list[j] : 0;
  }
}

template <typename T, bool SOURCE, int NH, int NQ, int NB>
__device__ __forceinline__ void bin_moments(const Candidates& cand, const BinTable& bins, int b, int p,
                                            const int (&d)[NB], const bool (&active)[NB], int sub, int C, int H,
                                            float eps, const float* const (&mats)[NQ],
                                            const float* const (&mat_sums)[NQ], float (&mean)[NB], float (&rstd)[NB],
                                            float (&dots)[NB][NQ][NH]) {
  float y_sum[NB], y_sq[NB], shift[NB];
  Taps taps[NB];
  const int lane = threadIdx.x & 31;
#pragma unroll
  for (int n = 0; n < NB; ++n) {
    y_sum[n] = 0.0f;
    y_sq[n] = 0.0f;
    shift[n] = 0.0f;
#pragma unroll
    for (int q = 0; q < NQ; ++q)
#pragma unroll
      for (int h = 0; h < NH; ++h) dots[n][q][h] = 0.0f;
    if (SOURCE && active[n]) taps[n] = bin_taps(bins, d[n]);
  }
  for (int c0 = 0; c0 < C; c0 += kVec * kLanesPerBin) {
    const int c = c0 + kVec * sub;
    float x[NB][kVec];
    bool load[NB];
    bool any = false;
#pragma unroll
    for (int n = 0; n < NB; ++n) {
#pragma unroll
      for (int k = 0; k < kVec; ++k) x[n][k] = 0.0f;
      load[n] = active[n] && c < C;
      any = any || load[n];
      if (load[n]) gather4<T, SOURCE>(cand, taps[n], b, p, d[n], C, c, x[n]);
    }
    if (c0 == 0) {
#pragma unroll
      for (int n = 0; n < NB; ++n) shift[n] = __shfl_sync(0xffffffffu, x[n][0], lane & ~(kLanesPerBin - 1));
    }
#pragma unroll
    for (int n = 0; n < NB; ++n) {
      if (load[n]) {
#pragma unroll
        for (int k = 0; k < kVec; ++k) {
          const float y = x[n][k] - shift[n];
          y_sum[n] += y;
          y_sq[n] = fmaf(y, y, y_sq[n]);
        }
      }
    }
    if (any) {
#pragma unroll
      for (int q = 0; q < NQ; ++q) {
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float4 m = *reinterpret_cast<const float4*>(mats[q] + h * C + c);
#pragma unroll
            for (int n = 0; n < NB; ++n) {
              if (load[n]) {
                float acc = dots[n][q][h];
                acc = fmaf(x[n][0] - shift[n], m.x, acc);
                acc = fmaf(x[n][1] - shift[n], m.y, acc);
                acc = fmaf(x[n][2] - shift[n], m.z, acc);
                acc = fmaf(x[n][3] - shift[n], m.w, acc);
                dots[n][q][h] = acc;
              }
            }
          }
        }
      }
    }
  }
#pragma unroll
  for (int n = 0; n < NB; ++n) {
    const float ys = group_sum(y_sum[n]);
    const float yq = group_sum(y_sq[n]);
    const float mean_y = ys / C;
    const float var = fmaxf(yq / C - mean_y * mean_y, 0.0f);
    rstd[n] = 1.0f / sqrtf(var + eps);
    mean[n] = shift[n] + mean_y;
#pragma unroll
    for (int q = 0; q < NQ; ++q)
#pragma unroll
      for (int h = 0; h < NH; ++h) {
        const float sum = group_sum(dots[n][q][h]);
        dots[n][q][h] = h < H ? rstd[n] * (sum - mean_y * mat_sums[q][h]) : 0.0f;
      }
  }
}

// Candidates per lane group in sweep 1: two where the registers allow it (bf16, NQ·NH <= 16); fp32
// keeps one, its measured configuration.
template <typename T, int NQ, int NH>
constexpr int kBinsPerGroup = (std::is_same<T, __nv_bfloat16>::value && NQ * NH <= 16) ? 2 : 1;

// Row sums of an (H, C) matrix in shared memory into sums[H], one warp per row.
__device__ void row_sums(const float* mat, int H, int C, float* sums) {
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  for (int h = warp; h < H; h += kWarps) {
    float acc = 0.0f;
    for (int c = lane; c < C; c += 32) acc += mat[h * C + c];
    acc = warp_sum(acc);
    if (lane == 0) sums[h] = acc;
  }
}

struct Row {
  int b, p;
  int64_t row;  // b·P + p
};

__device__ __forceinline__ Row this_row(int P) {
  Row r;
  r.row = blockIdx.x;
  r.b = static_cast<int>(r.row / P);
  r.p = static_cast<int>(r.row % P);
  return r;
}

// Shared-memory carve-up, in floats (ints share the 4-byte slots). The regions read with 16-byte
// loads (qt, mat2, idx, wt) come first: C % 4 == 0 keeps their offsets multiples of four floats.
struct SharedLayout {
  int qt, mat2, heads, idx, wt, mean, rstd, m_g, m_gx, extra0, extra1, alpha, dell, qx, valid, list, total;
};

__host__ __device__ inline SharedLayout shared_layout(int D, int C, int H, bool backward) {
  SharedLayout L;
  int o = 0;
  L.qt = o; o += H * C;
  L.mat2 = o; o += backward ? H * C : 0;  // ds in the backward
  L.heads = o; o += 8 * kMaxHeads;        // per-head scalars
  L.idx = o; o += 4 * D;
  L.wt = o; o += 4 * D;
  L.mean = o; o += D;
  L.rstd = o; o += D;
  L.m_g = o; o += backward ? D : 0;
  L.m_gx = o; o += backward ? D : 0;
  L.extra0 = o; o += backward ? D : 0;  // dattn
  L.extra1 = o; o += backward ? D : 0;  // dlogits
  L.alpha = o; o += H * D;              // logits, then α (forward); α (backward)
  L.dell = o; o += backward ? H * D : 0;
  L.qx = o; o += backward ? H * D : 0;
  L.valid = o; o += D;
  L.list = o; o += D;
  L.total = o;
  return L;
}

// Per-head scalar slots inside L.heads; the last holds one int, the number of valid bins.
enum HeadSlot { kC = 0, kQSum = 1, kDsSum = 2, kDelta = 3, kLse = 4, kADot = 5, kDc = 6, kCount = 7 };

// Sums the kWarps warps' partial sums acc (channels c .. c + V − 1 of every head, held by the
// lanes with own) in the fixed order w0 + (w1 + (w2 + w3)), so that the result does not depend on
// timing; it lands in warp 0's acc. buf is an (H, ·) scratch of row stride C whose columns
// c .. c + V − 1 no thread reads any more. Every thread of the block calls this.
template <int NH, int V>
__device__ __forceinline__ void sum_over_warps(float (&acc)[NH][V], float* buf, int C, int H, int c, bool own) {
  static_assert(V == 2 || V == 4, "float2 or float4 rows");
  const int warp = threadIdx.x >> 5;
#pragma unroll
  for (int w = kWarps - 1; w >= 0; --w) {
    if (warp == w && own) {
#pragma unroll
      for (int h = 0; h < NH; ++h) {
        if (h < H) {
          float* row = buf + h * C + c;
          if (w < kWarps - 1) {
            if constexpr (V == 4) {
              const float4 o = *reinterpret_cast<const float4*>(row);
              acc[h][0] += o.x; acc[h][1] += o.y; acc[h][2] += o.z; acc[h][3] += o.w;
            } else {
              const float2 o = *reinterpret_cast<const float2*>(row);
              acc[h][0] += o.x; acc[h][1] += o.y;
            }
          }
          if (w > 0) {
            if constexpr (V == 4) {
              *reinterpret_cast<float4*>(row) = make_float4(acc[h][0], acc[h][1], acc[h][2], acc[h][3]);
            } else {
              *reinterpret_cast<float2*>(row) = make_float2(acc[h][0], acc[h][1]);
            }
          }
        }
      }
    }
    if (w > 0) __syncthreads();
  }
}

// ---------------------------------------------------------------------------------------------
// Forward

// bf16 sweep 2 of the forward: each warp owns every kWarps-th valid bin, each lane kFwdVec
// consecutive channels of a 32·kFwdVec-channel chunk (8-byte loads, fp32 maths); the warps'
// partial s_h are then summed in a fixed order through qt_s, which the forward no longer needs.
template <bool SOURCE, int NH>
__device__ __forceinline__ void forward_sweep2_bf16(const Candidates& cand, const BinTable& bins, int nv, const Row& r,
                                                    int D, int C, int H, const float* mean_s, const float* rstd_s,
                                                    const float* alpha_s, float* qt_s, float* s_row) {
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  for (int c0 = 0; c0 < C; c0 += 32 * kFwdVec) {
    const int c = c0 + kFwdVec * lane;
    const bool own = c < C;
    float acc[NH][kFwdVec];
#pragma unroll
    for (int h = 0; h < NH; ++h)
#pragma unroll
      for (int k = 0; k < kFwdVec; ++k) acc[h][k] = 0.0f;
    if (own) {
      for (int j = warp; j < nv; j += kWarps) {
        const int d = bins.list[j];
        Taps taps;
        if (SOURCE) taps = bin_taps(bins, d);
        float xh[kFwdVec];
        gather4<__nv_bfloat16, SOURCE>(cand, taps, r.b, r.p, d, C, c, xh);
        const float mean = mean_s[d], rstd = rstd_s[d];
#pragma unroll
        for (int k = 0; k < kFwdVec; ++k) xh[k] = (xh[k] - mean) * rstd;
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float a = alpha_s[h * D + d];
#pragma unroll
            for (int k = 0; k < kFwdVec; ++k) acc[h][k] = fmaf(a, xh[k], acc[h][k]);
          }
        }
      }
    }
    sum_over_warps<NH, kFwdVec>(acc, qt_s, C, H, c, own);
    if (warp == 0 && own) {
#pragma unroll
      for (int h = 0; h < NH; ++h)
        if (h < H)
          *reinterpret_cast<float4*>(s_row + h * C + c) = make_float4(acc[h][0], acc[h][1], acc[h][2], acc[h][3]);
    }
  }
}

template <typename T, bool SOURCE, int NH>
__global__ void __launch_bounds__(kThreads) attention_fwd_kernel(Candidates cand, Problem prob, ForwardOut out) {
  extern __shared__ float4 smem_raw[];  // float4: 16-byte aligned
  float* smem = reinterpret_cast<float*>(smem_raw);
  const int D = prob.D, C = prob.C, H = prob.H;
  const SharedLayout L = shared_layout(D, C, H, false);
  const Row r = this_row(prob.P);
  float* qt_s = smem + L.qt;
  float* heads = smem + L.heads;
  float* mean_s = smem + L.mean;
  float* rstd_s = smem + L.rstd;
  float* ell_s = smem + L.alpha;  // (H, D)
  int* count_s = reinterpret_cast<int*>(heads + kCount * kMaxHeads);
  BinTable bins{reinterpret_cast<int*>(smem + L.idx), smem + L.wt, reinterpret_cast<int*>(smem + L.valid),
                reinterpret_cast<int*>(smem + L.list)};
  const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;

  for (int i = tid; i < H * C; i += kThreads) qt_s[i] = prob.qt[r.row * H * C + i];
  for (int h = tid; h < H; h += kThreads) heads[kC * kMaxHeads + h] = prob.c[r.row * H + h];
  fill_bins(cand, r.b, r.p, D, bins);
  __syncthreads();
  row_sums(qt_s, H, C, heads + kQSum * kMaxHeads);
  if (warp == kWarps - 1) compact_bins(bins, D, count_s);
  for (int d = tid; d < D; d += kThreads) {  // what sweep 1 leaves for the invalid bins
    if (!bins.valid[d]) {
      for (int h = 0; h < H; ++h) ell_s[h * D + d] = -kInf;
      mean_s[d] = 0.0f;
      rstd_s[d] = 0.0f;
      if (out.need_attn) out.logits[r.row * D + d] = 0.0f;
    }
  }
  __syncthreads();
  const int nv = *count_s;

  // Sweep 1: moments and logits of every valid bin.
  const int sub = tid % kLanesPerBin;
  const float* const mats[1] = {qt_s};
  const float* const sums[1] = {heads + kQSum * kMaxHeads};
  constexpr int NB = kBinsPerGroup<T, 1, NH>;
  for (int j0 = 0; j0 < nv; j0 += NB * kBinsPerSweep) {
    int d[NB];
    bool active[NB];
    pick_bins<NB>(bins, nv, j0, tid, d, active);
    float mean[NB], rstd[NB], dots[NB][1][NH];
    bin_moments<T, SOURCE, NH, 1, NB>(cand, bins, r.b, r.p, d, active, sub, C, H, prob.eps, mats, sums, mean, rstd,
                                      dots);
#pragma unroll
    for (int n = 0; n < NB; ++n) {
      if (sub == 0 && active[n]) {
        float logit_sum = 0.0f;
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float ell = dots[n][0][h] + heads[kC * kMaxHeads + h];
            ell_s[h * D + d[n]] = ell;
            logit_sum += ell;
          }
        }
        mean_s[d[n]] = mean[n];
        rstd_s[d[n]] = rstd[n];
        if (out.need_attn) out.logits[r.row * D + d[n]] = logit_sum;
      }
    }
  }
  __syncthreads();

  // Softmax over the valid bins, one warp per head: ell_s becomes α.
  for (int h = warp; h < H; h += kWarps) {
    float m = -kInf;
    for (int d = lane; d < D; d += 32) m = fmaxf(m, ell_s[h * D + d]);
    m = warp_max(m);
    const bool any = m > -kInf;
    float l = 0.0f;
    if (any)
      for (int d = lane; d < D; d += 32) l += expf(ell_s[h * D + d] - m);
    l = warp_sum(l);
    const float lse = any ? m + logf(l) : kInf;
    for (int d = lane; d < D; d += 32) ell_s[h * D + d] = any ? expf(ell_s[h * D + d] - lse) : 0.0f;
    if (lane == 0) out.lse[r.row * H + h] = lse;
  }
  __syncthreads();

  if (out.need_attn) {
    const float inv_h = 1.0f / H;
    for (int d = tid; d < D; d += kThreads) {
      float acc = 0.0f;
      for (int h = 0; h < H; ++h) acc += ell_s[h * D + d];
      out.attn[r.row * D + d] = acc * inv_h;
    }
  }

  // Sweep 2: s_h = Σ_i α_{h,i} x̂_i; fp32 one thread per channel.
  if constexpr (std::is_same<T, __nv_bfloat16>::value) {
    forward_sweep2_bf16<SOURCE, NH>(cand, bins, nv, r, D, C, H, mean_s, rstd_s, ell_s, qt_s, out.s + r.row * H * C);
  } else {
    for (int c = tid; c < C; c += kThreads) {
      float acc[NH];
#pragma unroll
      for (int h = 0; h < NH; ++h) acc[h] = 0.0f;
      for (int d = 0; d < D; ++d) {
        if (!bins.valid[d]) continue;
        const float xh = (gather1<T, SOURCE>(cand, bins, r.b, r.p, d, C, c) - mean_s[d]) * rstd_s[d];
#pragma unroll
        for (int h = 0; h < NH; ++h)
          if (h < H) acc[h] = fmaf(ell_s[h * D + d], xh, acc[h]);
      }
#pragma unroll
      for (int h = 0; h < NH; ++h)
        if (h < H) out.s[(r.row * H + h) * C + c] = acc[h];
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Backward

__device__ __forceinline__ void flush_taps(float* dmap, int C, int c, const int (&cur)[4], float (&g)[4]) {
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    if (cur[k] >= 0 && g[k] != 0.0f) atomicAdd(dmap + static_cast<int64_t>(cur[k]) * C + c, g[k]);
    g[k] = 0.0f;
  }
}

// V consecutive fp32 values (V = 2 or 4, 8- or 16-byte aligned).
template <int V>
__device__ __forceinline__ void load_vec(const float* p, float (&v)[V]) {
  if constexpr (V == 4) {
    const float4 q = *reinterpret_cast<const float4*>(p);
    v[0] = q.x; v[1] = q.y; v[2] = q.z; v[3] = q.w;
  } else {
    const float2 q = *reinterpret_cast<const float2*>(p);
    v[0] = q.x; v[1] = q.y;
  }
}

template <int V>
__device__ __forceinline__ void store_vec(float* p, const float (&v)[V]) {
  if constexpr (V == 4) {
    *reinterpret_cast<float4*>(p) = make_float4(v[0], v[1], v[2], v[3]);
  } else {
    *reinterpret_cast<float2*>(p) = make_float2(v[0], v[1]);
  }
}

// V consecutive values rounded to bf16 (round to nearest even, as __float2bfloat16).
template <int V>
__device__ __forceinline__ void store_bf16(__nv_bfloat16* p, const float (&v)[V]) {
  const __nv_bfloat162 a = __floats2bfloat162_rn(v[0], v[1]);
  if constexpr (V == 4) {
    const __nv_bfloat162 b = __floats2bfloat162_rn(v[2], v[3]);
    uint2 raw;
    raw.x = *reinterpret_cast<const unsigned*>(&a);
    raw.y = *reinterpret_cast<const unsigned*>(&b);
    *reinterpret_cast<uint2*>(p) = raw;
  } else {
    *reinterpret_cast<__nv_bfloat162*>(p) = a;
  }
}

// Channels c .. c + V − 1 of candidate d in bf16 storage.
template <bool SOURCE, int V>
__device__ __forceinline__ void gather_bf16(const Candidates& cand, const Taps& taps, int b, int p, int d, int C, int c,
                                            float (&x)[V]) {
  if constexpr (V == 4) {
    gather4<__nv_bfloat16, SOURCE>(cand, taps, b, p, d, C, c, x);
  } else {
    const float2 v = gather2<SOURCE>(cand, taps, b, p, d, C, c);
    x[0] = v.x; x[1] = v.y;
  }
}

// Adds g[k] (V channels from c) into the context gradient at the taps cur[k], then clears g.
template <int V>
__device__ __forceinline__ void flush_taps_vec(float* dmap, int C, int c, const int (&cur)[4], float (&g)[4][V]) {
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    bool any = false;
#pragma unroll
    for (int j = 0; j < V; ++j) any = any || g[k][j] != 0.0f;
    if (cur[k] >= 0 && any) {
      float* p = dmap + static_cast<int64_t>(cur[k]) * C + c;
#if __CUDA_ARCH__ >= 900  // vector atomics exist from sm_90 on
      if constexpr (V == 4) {
        atomicAdd(reinterpret_cast<float4*>(p), make_float4(g[k][0], g[k][1], g[k][2], g[k][3]));
      } else {
        atomicAdd(reinterpret_cast<float2*>(p), make_float2(g[k][0], g[k][1]));
      }
#else
#pragma unroll
      for (int j = 0; j < V; ++j) atomicAdd(p + j, g[k][j]);
#endif
    }
#pragma unroll
    for (int j = 0; j < V; ++j) g[k][j] = 0.0f;
  }
}

// Per-bin values sweep 2 of the backward reads from shared memory.
struct BackwardBins {
  const float *mean, *rstd, *m_g, *m_gx, *alpha, *dell;
};

// Channels per lane in the bf16 backward's sweep 2 (2 or 4). A lane holds q̃, ds and the dq̃
// accumulator of each of its channels for every head, 3·NH·V registers: with V = 4 even NH = 8
// needs about 160 registers per thread (three blocks per SM instead of four), so V = 2.
template <int NH>
constexpr int kBwdVec = 2;

// bf16 sweep 2 of the backward: each warp owns a contiguous quarter of the valid bins (so runs of
// bins on the same taps stay together), each lane V consecutive channels of a 32·V-channel chunk
// (one 4- or 8-byte load per tap, fp32 maths, vector atomics into the fp32 context gradient);
// the warps' partial dq̃_h are then summed in a fixed order through the chunk's columns of qt_s,
// which this chunk has already read into registers.
template <bool SOURCE, int NH>
__device__ __forceinline__ void backward_sweep2_bf16(const Candidates& cand, const BinTable& bins, int nv, const Row& r,
                                                     int D, int C, int H, float* qt_s, const float* ds_s,
                                                     const BackwardBins& bb, float* dmap, __nv_bfloat16* dx_row,
                                                     float* dqt_row) {
  constexpr int V = kBwdVec<NH>;
  const int warp = threadIdx.x >> 5, lane = threadIdx.x & 31;
  if (dx_row != nullptr) {  // the invalid bins' gradient is 0
    const float zero[V] = {};
    for (int d = warp; d < D; d += kWarps)
      if (!bins.valid[d])
        for (int c = V * lane; c < C; c += 32 * V) store_bf16<V>(dx_row + static_cast<int64_t>(d) * C + c, zero);
  }
  const int j_begin = warp * nv / kWarps, j_end = (warp + 1) * nv / kWarps;
  for (int c0 = 0; c0 < C; c0 += 32 * V) {
    const int c = c0 + V * lane;
    const bool own = c < C;
    float q_c[NH][V], ds_c[NH][V], acc[NH][V];
#pragma unroll
    for (int h = 0; h < NH; ++h) {
#pragma unroll
      for (int k = 0; k < V; ++k) {
        q_c[h][k] = 0.0f;
        ds_c[h][k] = 0.0f;
        acc[h][k] = 0.0f;
      }
      if (own && h < H) {
        load_vec<V>(qt_s + h * C + c, q_c[h]);
        load_vec<V>(ds_s + h * C + c, ds_c[h]);
      }
    }
    if (own) {
      int cur[4] = {-1, -1, -1, -1};
      float g[4][V];
#pragma unroll
      for (int k = 0; k < 4; ++k)
#pragma unroll
        for (int i = 0; i < V; ++i) g[k][i] = 0.0f;
      for (int j = j_begin; j < j_end; ++j) {
        const int d = bins.list[j];
        Taps taps;
        if (SOURCE) taps = bin_taps(bins, d);
        const float rstd = bb.rstd[d], mean = bb.mean[d];
        float xh[V], gx[V];
        gather_bf16<SOURCE, V>(cand, taps, r.b, r.p, d, C, c, xh);
#pragma unroll
        for (int i = 0; i < V; ++i) {
          xh[i] = (xh[i] - mean) * rstd;
          gx[i] = 0.0f;
        }
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float a = bb.alpha[h * D + d];
            const float dl = bb.dell[h * D + d];
#pragma unroll
            for (int i = 0; i < V; ++i) {
              gx[i] = fmaf(a, ds_c[h][i], gx[i]);
              gx[i] = fmaf(dl, q_c[h][i], gx[i]);
              acc[h][i] = fmaf(dl, xh[i], acc[h][i]);
            }
          }
        }
        const float mg = bb.m_g[d], mgx = bb.m_gx[d];
        float dx[V];
#pragma unroll
        for (int i = 0; i < V; ++i) dx[i] = rstd * (gx[i] - mg - xh[i] * mgx);
        if (SOURCE && dmap != nullptr) {
          if (taps.idx[0] != cur[0] || taps.idx[1] != cur[1] || taps.idx[2] != cur[2] || taps.idx[3] != cur[3]) {
            flush_taps_vec<V>(dmap, C, c, cur, g);
#pragma unroll
            for (int k = 0; k < 4; ++k) cur[k] = taps.idx[k];
          }
#pragma unroll
          for (int k = 0; k < 4; ++k)
#pragma unroll
            for (int i = 0; i < V; ++i) g[k][i] = fmaf(taps.wt[k], dx[i], g[k][i]);
        }
        if (dx_row != nullptr) store_bf16<V>(dx_row + static_cast<int64_t>(d) * C + c, dx);
      }
      if (SOURCE && dmap != nullptr) flush_taps_vec<V>(dmap, C, c, cur, g);
    }
    __syncthreads();  // every warp holds this chunk's q̃ columns: they become the scratch
    sum_over_warps<NH, V>(acc, qt_s, C, H, c, own);
    if (warp == 0 && own) {
#pragma unroll
      for (int h = 0; h < NH; ++h)
        if (h < H) store_vec<V>(dqt_row + h * C + c, acc[h]);
    }
  }
}

template <typename T, bool SOURCE, int NH>
__device__ __forceinline__ void backward_block(const Candidates& cand, const Problem& prob, const BackwardIo& io) {
  extern __shared__ float4 smem_raw[];  // float4: 16-byte aligned
  float* smem = reinterpret_cast<float*>(smem_raw);
  const int D = prob.D, C = prob.C, H = prob.H;
  const SharedLayout L = shared_layout(D, C, H, true);
  const Row r = this_row(prob.P);
  float* qt_s = smem + L.qt;
  float* ds_s = smem + L.mat2;
  float* heads = smem + L.heads;
  float* mean_s = smem + L.mean;
  float* rstd_s = smem + L.rstd;
  float* mg_s = smem + L.m_g;
  float* mgx_s = smem + L.m_gx;
  float* dattn_s = smem + L.extra0;
  float* dlog_s = smem + L.extra1;
  float* alpha_s = smem + L.alpha;
  float* dell_s = smem + L.dell;
  float* qx_s = smem + L.qx;
  int* count_s = reinterpret_cast<int*>(heads + kCount * kMaxHeads);
  BinTable bins{reinterpret_cast<int*>(smem + L.idx), smem + L.wt, reinterpret_cast<int*>(smem + L.valid),
                reinterpret_cast<int*>(smem + L.list)};
  const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;
  const float inv_h = 1.0f / H;

  for (int i = tid; i < H * C; i += kThreads) {
    qt_s[i] = prob.qt[r.row * H * C + i];
    ds_s[i] = io.ds[r.row * H * C + i];
  }
  for (int h = tid; h < H; h += kThreads) {
    heads[kC * kMaxHeads + h] = prob.c[r.row * H + h];
    heads[kLse * kMaxHeads + h] = io.lse[r.row * H + h];
  }
  for (int d = tid; d < D; d += kThreads) {
    dattn_s[d] = io.dattn != nullptr ? io.dattn[r.row * D + d] : 0.0f;
    dlog_s[d] = io.dlogits != nullptr ? io.dlogits[r.row * D + d] : 0.0f;
  }
  fill_bins(cand, r.b, r.p, D, bins);
  __syncthreads();
  row_sums(qt_s, H, C, heads + kQSum * kMaxHeads);
  row_sums(ds_s, H, C, heads + kDsSum * kMaxHeads);
  for (int h = warp; h < H; h += kWarps) {  // ds_h·s_h
    float acc = 0.0f;
    for (int c = lane; c < C; c += 32) acc = fmaf(ds_s[h * C + c], io.s[(r.row * H + h) * C + c], acc);
    acc = warp_sum(acc);
    if (lane == 0) heads[kDelta * kMaxHeads + h] = acc;
  }
  if (warp == kWarps - 1) compact_bins(bins, D, count_s);
  for (int d = tid; d < D; d += kThreads) {  // what sweep 1 leaves for the invalid bins
    if (!bins.valid[d]) {
      for (int h = 0; h < H; ++h) {
        alpha_s[h * D + d] = 0.0f;
        qx_s[h * D + d] = 0.0f;
        dell_s[h * D + d] = 0.0f;
      }
      mean_s[d] = 0.0f;
      rstd_s[d] = 0.0f;
    }
  }
  __syncthreads();
  const int nv = *count_s;

  // Sweep 1: moments, α, ds_h·x̂ and q̃_h·x̂ of every valid bin.
  const int sub = tid % kLanesPerBin;
  const float* const mats[2] = {qt_s, ds_s};
  const float* const sums[2] = {heads + kQSum * kMaxHeads, heads + kDsSum * kMaxHeads};
  constexpr int NB = kBinsPerGroup<T, 2, NH>;
  for (int j0 = 0; j0 < nv; j0 += NB * kBinsPerSweep) {
    int d[NB];
    bool active[NB];
    pick_bins<NB>(bins, nv, j0, tid, d, active);
    float mean[NB], rstd[NB], dots[NB][2][NH];
    bin_moments<T, SOURCE, NH, 2, NB>(cand, bins, r.b, r.p, d, active, sub, C, H, prob.eps, mats, sums, mean, rstd,
                                      dots);
#pragma unroll
    for (int n = 0; n < NB; ++n) {
      if (sub == 0 && active[n]) {
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float ell = dots[n][0][h] + heads[kC * kMaxHeads + h];
            alpha_s[h * D + d[n]] = expf(ell - heads[kLse * kMaxHeads + h]);
            qx_s[h * D + d[n]] = dots[n][0][h];
            dell_s[h * D + d[n]] = dots[n][1][h];  // ds_h·x̂ for now
          }
        }
        mean_s[d[n]] = mean[n];
        rstd_s[d[n]] = rstd[n];
      }
    }
  }
  __syncthreads();

  // a_h = (1/H) Σ_j α_{h,j} dattn_j (0 without dattn).
  for (int h = warp; h < H; h += kWarps) {
    float acc = 0.0f;
    for (int d = lane; d < D; d += 32) acc = fmaf(alpha_s[h * D + d], dattn_s[d], acc);
    acc = warp_sum(acc);
    if (lane == 0) heads[kADot * kMaxHeads + h] = acc * inv_h;
  }
  __syncthreads();

  // dℓ_{h,i} = α (dα − δ_h) + m_i dlogits_i with dα = ds_h·x̂_i + dattn_i / H and
  // δ_h = ds_h·s_h + a_h; the means over the channels of dx̂_i and dx̂_i ⊙ x̂_i, where
  // dx̂_i = Σ_h α_{h,i} ds_h + dℓ_{h,i} q̃_h, from per-bin scalars alone.
  for (int d = tid; d < D; d += kThreads) {
    float mg = 0.0f, mgx = 0.0f;
    if (bins.valid[d]) {
      for (int h = 0; h < H; ++h) {
        const float a = alpha_s[h * D + d];
        const float dsx = dell_s[h * D + d];
        const float d_alpha = dsx + dattn_s[d] * inv_h;
        const float dl = a * (d_alpha - (heads[kDelta * kMaxHeads + h] + heads[kADot * kMaxHeads + h])) + dlog_s[d];
        dell_s[h * D + d] = dl;
        mg += a * heads[kDsSum * kMaxHeads + h] + dl * heads[kQSum * kMaxHeads + h];
        mgx += a * dsx + dl * qx_s[h * D + d];
      }
    }
    mg_s[d] = mg / C;
    mgx_s[d] = mgx / C;
  }
  __syncthreads();

  for (int h = warp; h < H; h += kWarps) {  // dc_h = Σ_i dℓ_{h,i}
    float acc = 0.0f;
    for (int d = lane; d < D; d += 32) acc += dell_s[h * D + d];
    acc = warp_sum(acc);
    if (lane == 0) io.dc[r.row * H + h] = acc;
  }

  // Sweep 2: dq̃_h = Σ_i dℓ_{h,i} x̂_i and dX_i = (dx̂_i − mean dx̂_i − x̂_i mean(dx̂_i ⊙ x̂_i)) / σ_i,
  // one thread per channel.
  float* dmap = (SOURCE && io.dcontext != nullptr)
                    ? io.dcontext + static_cast<int64_t>(r.b) * cand.h * cand.w * C
                    : nullptr;
  T* dx_row = (!SOURCE && io.dx != nullptr) ? static_cast<T*>(io.dx) + r.row * D * C : nullptr;
  if constexpr (std::is_same<T, __nv_bfloat16>::value) {
    const BackwardBins bb{mean_s, rstd_s, mg_s, mgx_s, alpha_s, dell_s};
    backward_sweep2_bf16<SOURCE, NH>(cand, bins, nv, r, D, C, H, qt_s, ds_s, bb, dmap, dx_row,
                                     io.dqt + r.row * H * C);
  } else {
    for (int c = tid; c < C; c += kThreads) {
      float q_c[NH], ds_c[NH], acc[NH];
#pragma unroll
      for (int h = 0; h < NH; ++h) {
        q_c[h] = h < H ? qt_s[h * C + c] : 0.0f;
        ds_c[h] = h < H ? ds_s[h * C + c] : 0.0f;
        acc[h] = 0.0f;
      }
      int cur[4] = {-1, -1, -1, -1};
      float g[4] = {0.0f, 0.0f, 0.0f, 0.0f};
      for (int d = 0; d < D; ++d) {
        if (!bins.valid[d]) {
          if (dx_row != nullptr) store1(dx_row + static_cast<int64_t>(d) * C + c, 0.0f);
          continue;
        }
        const float rstd = rstd_s[d];
        const float xh = (gather1<T, SOURCE>(cand, bins, r.b, r.p, d, C, c) - mean_s[d]) * rstd;
        float gx = 0.0f;
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float dl = dell_s[h * D + d];
            gx = fmaf(alpha_s[h * D + d], ds_c[h], gx);
            gx = fmaf(dl, q_c[h], gx);
            acc[h] = fmaf(dl, xh, acc[h]);
          }
        }
        const float dxv = rstd * (gx - mg_s[d] - xh * mgx_s[d]);
        if (dmap != nullptr) {
          const int* idx = bins.idx + 4 * d;
          if (idx[0] != cur[0] || idx[1] != cur[1] || idx[2] != cur[2] || idx[3] != cur[3]) {
            flush_taps(dmap, C, c, cur, g);
#pragma unroll
            for (int k = 0; k < 4; ++k) cur[k] = idx[k];
          }
#pragma unroll
          for (int k = 0; k < 4; ++k) g[k] = fmaf(bins.wt[4 * d + k], dxv, g[k]);
        }
        if (dx_row != nullptr) store1(dx_row + static_cast<int64_t>(d) * C + c, dxv);
      }
      if (dmap != nullptr) flush_taps(dmap, C, c, cur, g);
#pragma unroll
      for (int h = 0; h < NH; ++h)
        if (h < H) io.dqt[(r.row * H + h) * C + c] = acc[h];
    }
  }
}

template <bool SOURCE, int NH>
__global__ void __launch_bounds__(kThreads) attention_bwd_kernel(Candidates cand, Problem prob, BackwardIo io) {
  backward_block<float, SOURCE, NH>(cand, prob, io);
}

// The bf16 sweep 2 holds 3·NH·kBwdVec accumulators and operands per lane: one block per SM as the
// bound lets ptxas use the registers it needs instead of spilling (NH = 16).
template <bool SOURCE, int NH>
__global__ void __launch_bounds__(kThreads, 1) attention_bwd_kernel_bf16(Candidates cand, Problem prob,
                                                                         BackwardIo io) {
  backward_block<__nv_bfloat16, SOURCE, NH>(cand, prob, io);
}

// ---------------------------------------------------------------------------------------------
// Launchers

template <typename Kernel, typename Io>
cudaError_t launch(Kernel kernel, size_t shared, cudaStream_t stream, const Candidates& cand, const Problem& prob,
                   const Io& io) {
  if (shared > 48 * 1024) {  // above the default limit a kernel must opt in
    const cudaError_t err =
        cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(shared));
    if (err != cudaSuccess) return err;
  }
  kernel<<<prob.B * prob.P, kThreads, shared, stream>>>(cand, prob, io);
  return cudaGetLastError();
}

template <typename T, bool SOURCE, int NH>
cudaError_t run(const Candidates& cand, const Problem& prob, const ForwardOut& out, size_t shared,
                cudaStream_t stream) {
  return launch(attention_fwd_kernel<T, SOURCE, NH>, shared, stream, cand, prob, out);
}

template <typename T, bool SOURCE, int NH>
cudaError_t run(const Candidates& cand, const Problem& prob, const BackwardIo& io, size_t shared,
                cudaStream_t stream) {
  if constexpr (std::is_same<T, __nv_bfloat16>::value) {
    return launch(attention_bwd_kernel_bf16<SOURCE, NH>, shared, stream, cand, prob, io);
  } else {
    return launch(attention_bwd_kernel<SOURCE, NH>, shared, stream, cand, prob, io);
  }
}

template <typename T, bool SOURCE, typename Io>
cudaError_t run_heads(const Candidates& cand, const Problem& prob, const Io& io, size_t shared, cudaStream_t stream) {
  return prob.H <= 8 ? run<T, SOURCE, 8>(cand, prob, io, shared, stream)
                     : run<T, SOURCE, 16>(cand, prob, io, shared, stream);
}

template <typename Io>
cudaError_t dispatch(const Candidates& cand, const Problem& prob, const Io& io, bool backward, cudaStream_t stream) {
  if (prob.B * prob.P == 0) return cudaSuccess;
  const size_t shared = sizeof(float) * shared_layout(prob.D, prob.C, prob.H, backward).total;
  const bool bf16 = cand.storage == Storage::kBFloat16;
  if (cand.source) {
    return bf16 ? run_heads<__nv_bfloat16, true>(cand, prob, io, shared, stream)
                : run_heads<float, true>(cand, prob, io, shared, stream);
  }
  return bf16 ? run_heads<__nv_bfloat16, false>(cand, prob, io, shared, stream)
              : run_heads<float, false>(cand, prob, io, shared, stream);
}

}  // namespace

size_t forward_shared_bytes(const Candidates&, const Problem& prob) {
  return sizeof(float) * shared_layout(prob.D, prob.C, prob.H, false).total;
}

size_t backward_shared_bytes(const Candidates&, const Problem& prob) {
  return sizeof(float) * shared_layout(prob.D, prob.C, prob.H, true).total;
}

cudaError_t launch_forward(const Candidates& cand, const Problem& prob, const ForwardOut& out, cudaStream_t stream) {
  return dispatch(cand, prob, out, false, stream);
}

cudaError_t launch_backward(const Candidates& cand, const Problem& prob, const BackwardIo& io, cudaStream_t stream) {
  return dispatch(cand, prob, io, true, stream);
}

}  // namespace depthformer
