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
// its pixel's state, O(H·C + H·D) in shared memory, so no P·D·C tensor exists. Each kernel makes
// two sweeps over the bins:
//  1. statistics: groups of kLanesPerBin lanes per bin, each lane a float4 of channels every
//     4·kLanesPerBin channels, accumulate the raw sums Σ y, Σ y² (y = X − X[0], a shift for a
//     stable variance) and Σ y q̃_h (and Σ y ds_h in the backward), reduced over the group by
//     shuffles. Since x̂ = (y − ȳ)/σ, q̃_h·x̂ = (Σ y q̃_h − ȳ Σ q̃_h)/σ: one pass gives the moments
//     and every head's logit. Between the sweeps the softmax (one warp per head) runs over the
//     logits kept in shared memory.
//  2. accumulation: one thread per channel walks the valid bins in order, regathers the sample,
//     and accumulates s_h (forward), or dq̃_h and the candidate gradient (backward). The bins'
//     gathers are coalesced over the channels (channels-last map). In the backward, consecutive
//     bins that share all four bilinear taps (far bins often do) add their context gradients in
//     registers and issue one set of fp32 atomics.
//
// Bilinear taps follow grid_sample(mode="bilinear", padding_mode="zeros", align_corners=False) at
// the pixel coordinates (u', v') = x'[:2] / max(x'[2], 1e-3) (correctly rounded division): corner
// (⌊u'⌋, ⌊v'⌋), weights (x0 + 1 − u', u' − x0) per axis, a tap outside the map weighs 0.
#include "epipolar_attention.h"

#include <cuda_bf16.h>

#include <cmath>

namespace depthformer {
namespace {

constexpr int kWarps = kThreads / 32;
constexpr int kLanesPerBin = 4;                      // lanes that share one bin in sweep 1
constexpr int kBinsPerSweep = kThreads / kLanesPerBin;
constexpr int kVec = 4;                              // channels per lane per load (C % 4 == 0)
constexpr float kInf = INFINITY;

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
__device__ __forceinline__ float load1(const __nv_bfloat16* p) { return __bfloat162float(*p); }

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

__device__ __forceinline__ void store1(float* p, float v) { *p = v; }
__device__ __forceinline__ void store1(__nv_bfloat16* p, float v) { *p = __float2bfloat16(v); }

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

// Shared-memory view of a bin's taps (source) and validity.
struct BinTable {
  int* idx;    // (D, 4)
  float* wt;   // (D, 4)
  int* valid;  // (D,)
};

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
__device__ __forceinline__ void gather4(const Candidates& cand, const BinTable& bins, int b, int p, int d, int C,
                                        int c, float out[kVec]) {
  if (SOURCE) {
    const T* map = static_cast<const T*>(cand.context) + static_cast<int64_t>(b) * cand.h * cand.w * C;
#pragma unroll
    for (int j = 0; j < kVec; ++j) out[j] = 0.0f;
#pragma unroll
    for (int k = 0; k < 4; ++k) {
      const int idx = bins.idx[4 * d + k];
      if (idx >= 0) {
        float v[kVec];
        load4(map + static_cast<int64_t>(idx) * C + c, v);
        const float wt = bins.wt[4 * d + k];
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

// Moments of candidate d over the C channels, by the kLanesPerBin lanes of its group (`sub` the
// lane's index in it; every lane of the warp calls this, `active` false for padding bins):
// mean and rstd of X, and for each of the NQ (H, C) matrices `mats` in shared memory the products
// mats_h·x̂ (the shift cancels in them). The result is the same in every lane of the group.
template <typename T, bool SOURCE, int NH, int NQ>
__device__ __forceinline__ void bin_moments(const Candidates& cand, const BinTable& bins, int b, int p, int d,
                                            bool active, int sub, int C, int H, float eps,
                                            const float* const (&mats)[NQ], const float* const (&mat_sums)[NQ],
                                            float& mean, float& rstd, float (&dots)[NQ][NH]) {
  float y_sum = 0.0f, y_sq = 0.0f, shift = 0.0f;
#pragma unroll
  for (int q = 0; q < NQ; ++q)
#pragma unroll
    for (int h = 0; h < NH; ++h) dots[q][h] = 0.0f;
  const int lane = threadIdx.x & 31;
  for (int c0 = 0; c0 < C; c0 += kVec * kLanesPerBin) {
    const int c = c0 + kVec * sub;
    float x[kVec] = {0.0f, 0.0f, 0.0f, 0.0f};
    const bool load = active && c < C;
    if (load) gather4<T, SOURCE>(cand, bins, b, p, d, C, c, x);
    if (c0 == 0) shift = __shfl_sync(0xffffffffu, x[0], lane & ~(kLanesPerBin - 1));
    if (load) {
#pragma unroll
      for (int j = 0; j < kVec; ++j) {
        const float y = x[j] - shift;
        y_sum += y;
        y_sq = fmaf(y, y, y_sq);
      }
#pragma unroll
      for (int q = 0; q < NQ; ++q) {
#pragma unroll
        for (int h = 0; h < NH; ++h) {
          if (h < H) {
            const float4 m = *reinterpret_cast<const float4*>(mats[q] + h * C + c);
            float acc = dots[q][h];
            acc = fmaf(x[0] - shift, m.x, acc);
            acc = fmaf(x[1] - shift, m.y, acc);
            acc = fmaf(x[2] - shift, m.z, acc);
            acc = fmaf(x[3] - shift, m.w, acc);
            dots[q][h] = acc;
          }
        }
      }
    }
  }
  y_sum = group_sum(y_sum);
  y_sq = group_sum(y_sq);
  const float mean_y = y_sum / C;
  const float var = fmaxf(y_sq / C - mean_y * mean_y, 0.0f);
  rstd = 1.0f / sqrtf(var + eps);
  mean = shift + mean_y;
#pragma unroll
  for (int q = 0; q < NQ; ++q)
#pragma unroll
    for (int h = 0; h < NH; ++h) {
      const float sum = group_sum(dots[q][h]);
      dots[q][h] = h < H ? rstd * (sum - mean_y * mat_sums[q][h]) : 0.0f;
    }
}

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

// Shared-memory carve-up, in floats (ints share the 4-byte slots).
struct SharedLayout {
  int qt, mat2, heads, mean, rstd, m_g, m_gx, extra0, extra1, alpha, dell, qx, idx, wt, valid, total;
};

__host__ __device__ inline SharedLayout shared_layout(int D, int C, int H, bool backward) {
  SharedLayout L;
  int o = 0;
  L.qt = o; o += H * C;
  L.mat2 = o; o += backward ? H * C : 0;  // ds in the backward
  L.heads = o; o += 8 * kMaxHeads;        // per-head scalars
  L.mean = o; o += D;
  L.rstd = o; o += D;
  L.m_g = o; o += backward ? D : 0;
  L.m_gx = o; o += backward ? D : 0;
  L.extra0 = o; o += backward ? D : 0;  // dattn
  L.extra1 = o; o += backward ? D : 0;  // dlogits
  L.alpha = o; o += H * D;              // logits, then α (forward); α (backward)
  L.dell = o; o += backward ? H * D : 0;
  L.qx = o; o += backward ? H * D : 0;
  L.idx = o; o += 4 * D;
  L.wt = o; o += 4 * D;
  L.valid = o; o += D;
  L.total = o;
  return L;
}

// Per-head scalar slots inside L.heads.
enum HeadSlot { kC = 0, kQSum = 1, kDsSum = 2, kDelta = 3, kLse = 4, kADot = 5, kDc = 6 };

// ---------------------------------------------------------------------------------------------
// Forward

template <typename T, bool SOURCE, int NH>
__global__ void __launch_bounds__(kThreads) attention_fwd_kernel(Candidates cand, Problem prob, ForwardOut out) {
  extern __shared__ float smem[];
  const int D = prob.D, C = prob.C, H = prob.H;
  const SharedLayout L = shared_layout(D, C, H, false);
  const Row r = this_row(prob.P);
  float* qt_s = smem + L.qt;
  float* heads = smem + L.heads;
  float* mean_s = smem + L.mean;
  float* rstd_s = smem + L.rstd;
  float* ell_s = smem + L.alpha;  // (H, D)
  BinTable bins{reinterpret_cast<int*>(smem + L.idx), smem + L.wt, reinterpret_cast<int*>(smem + L.valid)};
  const int tid = threadIdx.x, warp = tid >> 5, lane = tid & 31;

  for (int i = tid; i < H * C; i += kThreads) qt_s[i] = prob.qt[r.row * H * C + i];
  for (int h = tid; h < H; h += kThreads) heads[kC * kMaxHeads + h] = prob.c[r.row * H + h];
  fill_bins(cand, r.b, r.p, D, bins);
  __syncthreads();
  row_sums(qt_s, H, C, heads + kQSum * kMaxHeads);
  __syncthreads();

  // Sweep 1: moments and logits of every bin.
  const int sub = tid % kLanesPerBin;
  const float* const mats[1] = {qt_s};
  const float* const sums[1] = {heads + kQSum * kMaxHeads};
  for (int d0 = 0; d0 < D; d0 += kBinsPerSweep) {
    const int d = d0 + tid / kLanesPerBin;
    const bool active = d < D && bins.valid[d < D ? d : 0];
    float mean, rstd, dots[1][NH];
    bin_moments<T, SOURCE, NH, 1>(cand, bins, r.b, r.p, d, active, sub, C, H, prob.eps, mats, sums, mean, rstd,
                                  dots);
    if (sub == 0 && d < D) {
      float logit_sum = 0.0f;
#pragma unroll
      for (int h = 0; h < NH; ++h) {
        if (h < H) {
          const float ell = dots[0][h] + heads[kC * kMaxHeads + h];
          ell_s[h * D + d] = active ? ell : -kInf;
          logit_sum += ell;
        }
      }
      mean_s[d] = active ? mean : 0.0f;
      rstd_s[d] = active ? rstd : 0.0f;
      if (out.need_attn) out.logits[r.row * D + d] = active ? logit_sum : 0.0f;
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

  // Sweep 2: s_h = Σ_i α_{h,i} x̂_i, one thread per channel.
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

// ---------------------------------------------------------------------------------------------
// Backward

__device__ __forceinline__ void flush_taps(float* dmap, int C, int c, const int (&cur)[4], float (&g)[4]) {
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    if (cur[k] >= 0 && g[k] != 0.0f) atomicAdd(dmap + static_cast<int64_t>(cur[k]) * C + c, g[k]);
    g[k] = 0.0f;
  }
}

template <typename T, bool SOURCE, int NH>
__global__ void __launch_bounds__(kThreads) attention_bwd_kernel(Candidates cand, Problem prob, BackwardIo io) {
  extern __shared__ float smem[];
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
  BinTable bins{reinterpret_cast<int*>(smem + L.idx), smem + L.wt, reinterpret_cast<int*>(smem + L.valid)};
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
  __syncthreads();

  // Sweep 1: moments, α, ds_h·x̂ and q̃_h·x̂ of every bin.
  const int sub = tid % kLanesPerBin;
  const float* const mats[2] = {qt_s, ds_s};
  const float* const sums[2] = {heads + kQSum * kMaxHeads, heads + kDsSum * kMaxHeads};
  for (int d0 = 0; d0 < D; d0 += kBinsPerSweep) {
    const int d = d0 + tid / kLanesPerBin;
    const bool active = d < D && bins.valid[d < D ? d : 0];
    float mean, rstd, dots[2][NH];
    bin_moments<T, SOURCE, NH, 2>(cand, bins, r.b, r.p, d, active, sub, C, H, prob.eps, mats, sums, mean, rstd,
                                  dots);
    if (sub == 0 && d < D) {
#pragma unroll
      for (int h = 0; h < NH; ++h) {
        if (h < H) {
          const float ell = dots[0][h] + heads[kC * kMaxHeads + h];
          alpha_s[h * D + d] = active ? expf(ell - heads[kLse * kMaxHeads + h]) : 0.0f;
          qx_s[h * D + d] = active ? dots[0][h] : 0.0f;
          dell_s[h * D + d] = active ? dots[1][h] : 0.0f;  // ds_h·x̂ for now
        }
      }
      mean_s[d] = active ? mean : 0.0f;
      rstd_s[d] = active ? rstd : 0.0f;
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
  return launch(attention_bwd_kernel<T, SOURCE, NH>, shared, stream, cand, prob, io);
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
