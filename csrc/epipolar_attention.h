// Launchers of the fused epipolar cross-attention kernels (paper §3.2; docs/design.md, "The fused
// op and its backends"). Plain pointers and sizes only: the kernels' translation unit includes no
// torch header, and the operator file (epipolar_attention_ops.cpp) owns every tensor.
//
// Shapes: B samples, P = h·w target pixels (row-major), D bins, C channels, H heads.
#pragma once

#include <cstdint>

#include <cuda_runtime.h>

namespace depthformer {

constexpr int kThreads = 128;  // one block of 4 warps per target pixel
constexpr int kMaxHeads = 16;  // per-thread accumulators are arrays of this size
constexpr int kMaxChannels = 512;
constexpr int kMaxBins = 1024;

enum class Storage { kFloat32, kBFloat16 };

// Where the candidates come from: sampled from a channels-last context map (source) or read
// from a given (B, P, D, C) volume.
struct Candidates {
  bool source;
  Storage storage;
  // source: (B, h, w, C) contiguous context; (B, 30) fp32 rows K⁻¹ | T_ctx_tgt[:3, :4] | K;
  // (B, D) fp32 bins in metres; validity bounds as the reference's in_view_mask compares them.
  const void* context;
  const float* geometry;
  const float* depth_bins;
  int h, w;
  float min_depth, lo, u_hi, v_hi;
  // volume: (B, P, D, C) features with unit channel stride, (B, P, D) bool validity.
  const void* x;
  int64_t sx_b, sx_p, sx_d;
  const bool* valid;
  int64_t sv_b, sv_p, sv_d;
};

struct Problem {
  int B, P, D, C, H;
  float eps;  // LayerNorm epsilon of the candidates
  const float* qt;  // (B, P, H, C) effective queries q̃
  const float* c;   // (B, P, H) logit offsets
};

// s (B, P, H, C) fp32; lse (B, P, H) fp32 (+inf without a valid candidate); attn, logits
// (B, P, D) fp32, written only when need_attn (else may be null).
struct ForwardOut {
  float* s;
  float* lse;
  float* attn;
  float* logits;
  bool need_attn;
};

// Saved forward outputs, incoming gradients, outgoing gradients. dattn / dlogits may be null.
// dcontext: (B, h, w, C) fp32, zeroed by the caller (source); dx: (B, P, D, C) in the volume's
// storage dtype (volume); either may be null when its gradient is not needed.
struct BackwardIo {
  const float* s;
  const float* lse;
  const float* ds;
  const float* dattn;
  const float* dlogits;
  float* dcontext;
  void* dx;
  float* dqt;
  float* dc;
};

// Dynamic shared memory (bytes) of one block.
size_t forward_shared_bytes(const Candidates& cand, const Problem& prob);
size_t backward_shared_bytes(const Candidates& cand, const Problem& prob);

// Launch on `stream`; return the CUDA error of the launch (cudaSuccess when fine).
cudaError_t launch_forward(const Candidates& cand, const Problem& prob, const ForwardOut& out, cudaStream_t stream);
cudaError_t launch_backward(const Candidates& cand, const Problem& prob, const BackwardIo& io, cudaStream_t stream);

}  // namespace depthformer
