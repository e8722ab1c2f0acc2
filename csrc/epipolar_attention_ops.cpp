// The fused epipolar cross-attention core as torch.library operators (docs/design.md, "The fused op
// and its backends"): schemas in the `depthformer` namespace, CUDA implementations that launch the
// kernels of epipolar_attention.cu, and Meta implementations (shapes only, symbolic sizes allowed)
// for torch.compile, AOT tracing and torch.library.opcheck. The autograd formula is registered from
// Python (depthformer/ops/cuda_backend.py), which also runs the dense parts around these ops.
//
// The operands are those of the Triton backend's ops: q (B, P, C) fp32 queries, w_blocks (C, H·C)
// the block-diagonal folded key weight (so q̃ = q @ w_blocks is rebuilt here, not saved), c (B, P, H)
// fp32 logit offsets. Unlike the Triton ops the forward returns no per-head α: the backward kernel
// recomputes every bin's α from lse before it needs their sum.
#include <ATen/ATen.h>
#include <ATen/Context.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cmath>
#include <optional>
#include <tuple>

#include "epipolar_attention.h"

namespace depthformer {
namespace {

using at::Tensor;
using Outputs = std::tuple<Tensor, Tensor, Tensor, Tensor>;

void check_common(const Tensor& q, const Tensor& w_blocks, const Tensor& c, int64_t B, int64_t P, int64_t C) {
  TORCH_CHECK(q.dim() == 3 && q.size(0) == B && q.size(1) == P && q.size(2) == C,
              "q: expected (B, P, C) = (", B, ", ", P, ", ", C, "), got ", q.sizes());
  TORCH_CHECK(c.dim() == 3 && c.size(0) == B && c.size(1) == P, "c: expected (B, P, H) = (", B, ", ", P,
              ", H), got ", c.sizes());
  const int64_t H = c.size(2);
  TORCH_CHECK(w_blocks.dim() == 2 && w_blocks.size(0) == C && w_blocks.size(1) == H * C,
              "w_blocks: expected (C, H·C) = (", C, ", ", H * C, ") from key_blocks, got ", w_blocks.sizes());
  for (const Tensor* t : {&q, &w_blocks, &c})
    TORCH_CHECK(t->scalar_type() == at::kFloat, "q, w_blocks and c must be float32, got ", t->scalar_type());
  TORCH_CHECK(H >= 1 && H <= kMaxHeads, "H = ", H, " heads: the kernels hold at most ", kMaxHeads);
  TORCH_CHECK(C % 4 == 0 && C <= kMaxChannels, "C = ", C, ": the kernels need C % 4 == 0 and C <= ", kMaxChannels);
}

Storage storage_of(const Tensor& features) {
  TORCH_CHECK(features.scalar_type() == at::kFloat || features.scalar_type() == at::kBFloat16,
              "candidate features must be float32 or bfloat16, got ", features.scalar_type());
  return features.scalar_type() == at::kBFloat16 ? Storage::kBFloat16 : Storage::kFloat32;
}

// q̃ = q @ w_blocks: (B, P, H, C) fp32 contiguous (cuBLAS; TF32 as the caller's matmul setting).
Tensor effective_query(const Tensor& q, const Tensor& w_blocks) {
  const int64_t B = q.size(0), P = q.size(1), C = q.size(2);
  return at::matmul(q.reshape({B * P, C}), w_blocks).reshape({B, P, w_blocks.size(1) / C, C}).contiguous();
}

// The adjoint of effective_query: dq (B, P, C), dw_blocks (C, H·C), every block.
std::tuple<Tensor, Tensor> query_grads(const Tensor& q, const Tensor& w_blocks, const Tensor& dqt) {
  const int64_t B = q.size(0), P = q.size(1), C = q.size(2);
  const Tensor rows = dqt.reshape({B * P, w_blocks.size(1)});
  Tensor dq = at::matmul(rows, w_blocks.t()).reshape({B, P, C});
  Tensor dw = at::matmul(q.reshape({B * P, C}).t(), rows);
  return {dq, dw};
}

Problem make_problem(const Tensor& qt, const Tensor& c, int64_t D, double eps) {
  Problem prob;
  prob.B = static_cast<int>(qt.size(0));
  prob.P = static_cast<int>(qt.size(1));
  prob.H = static_cast<int>(qt.size(2));
  prob.C = static_cast<int>(qt.size(3));
  prob.D = static_cast<int>(D);
  prob.eps = static_cast<float>(eps);
  prob.qt = qt.data_ptr<float>();
  prob.c = c.data_ptr<float>();
  return prob;
}

void check_shared(size_t bytes) {
  int device = 0, limit = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&limit, cudaDevAttrMaxSharedMemoryPerBlockOptin, device));
  TORCH_CHECK(bytes <= static_cast<size_t>(limit), "a pixel's state needs ", bytes,
              " bytes of shared memory, more than the device's ", limit, " (fewer bins, channels or heads)");
}

// --- EpipolarSource --------------------------------------------------------------------------

struct SourceInputs {
  Tensor context, geometry, bins;
  Candidates cand;
};

SourceInputs source_inputs(const Tensor& context, const Tensor& geometry, const Tensor& depth_bins, double min_depth,
                           double tolerance_px) {
  TORCH_CHECK(context.dim() == 4, "context: expected (B, h, w, C) channels-last, got ", context.sizes());
  const int64_t B = context.size(0), h = context.size(1), w = context.size(2);
  TORCH_CHECK(geometry.dim() == 2 && geometry.size(0) == B && geometry.size(1) == 30,
              "geometry: expected (B, 30) rows K⁻¹ | T[:3, :4] | K, got ", geometry.sizes());
  TORCH_CHECK(depth_bins.dim() == 2 && depth_bins.size(0) == B, "depth_bins: expected (B, D), got ",
              depth_bins.sizes());
  TORCH_CHECK(depth_bins.size(1) <= kMaxBins, "D = ", depth_bins.size(1), " bins: at most ", kMaxBins);
  SourceInputs in;
  // The kernels read four channels at a time (C % 4 == 0): a contiguous map whose start is not
  // aligned to four elements (a view into another tensor) is copied.
  in.context = context.contiguous();
  if (reinterpret_cast<uintptr_t>(in.context.data_ptr()) % (4 * in.context.element_size()) != 0)
    in.context = in.context.clone();
  in.geometry = geometry.to(at::kFloat).contiguous();
  in.bins = depth_bins.to(at::kFloat).contiguous();
  Candidates& cand = in.cand;
  cand = Candidates{};
  cand.source = true;
  cand.storage = storage_of(context);
  cand.context = in.context.data_ptr();
  cand.geometry = in.geometry.data_ptr<float>();
  cand.depth_bins = in.bins.data_ptr<float>();
  cand.h = static_cast<int>(h);
  cand.w = static_cast<int>(w);
  const float tol = static_cast<float>(tolerance_px);
  cand.min_depth = static_cast<float>(min_depth);
  cand.lo = -tol;
  cand.u_hi = static_cast<float>(w - 1) + tol;
  cand.v_hi = static_cast<float>(h - 1) + tol;
  return in;
}

Outputs forward_outputs(const Tensor& q, int64_t B, int64_t P, int64_t H, int64_t C, int64_t D, bool need_attn) {
  const auto f32 = q.options().dtype(at::kFloat);
  Tensor s = at::empty({B, P, H, C}, f32);
  Tensor attn = need_attn ? at::empty({B, P, D}, f32) : at::empty({0}, f32);
  Tensor logits = need_attn ? at::empty({B, P, D}, f32) : at::empty({0}, f32);
  Tensor lse = at::empty({B, P, H}, f32);
  return {s, attn, logits, lse};
}

Outputs run_forward(const Candidates& cand, const Tensor& q, const Tensor& w_blocks, const Tensor& c, int64_t D,
                    double eps, bool need_attn) {
  const Tensor qt = effective_query(q, w_blocks);
  const Tensor c32 = c.contiguous();
  const Problem prob = make_problem(qt, c32, D, eps);
  auto outs = forward_outputs(q, prob.B, prob.P, prob.H, prob.C, D, need_attn);
  ForwardOut out;
  out.s = std::get<0>(outs).data_ptr<float>();
  out.attn = need_attn ? std::get<1>(outs).data_ptr<float>() : nullptr;
  out.logits = need_attn ? std::get<2>(outs).data_ptr<float>() : nullptr;
  out.lse = std::get<3>(outs).data_ptr<float>();
  out.need_attn = need_attn;
  check_shared(forward_shared_bytes(cand, prob));
  C10_CUDA_CHECK(launch_forward(cand, prob, out, c10::cuda::getCurrentCUDAStream()));
  return outs;
}

struct Grads {
  Tensor ds, dattn, dlogits;
};

Grads incoming(const Tensor& ds, const std::optional<Tensor>& dattn, const std::optional<Tensor>& dlogits) {
  Grads g;
  g.ds = ds.to(at::kFloat).contiguous();
  if (dattn.has_value() && dattn->defined()) g.dattn = dattn->to(at::kFloat).contiguous();
  if (dlogits.has_value() && dlogits->defined()) g.dlogits = dlogits->to(at::kFloat).contiguous();
  return g;
}

// Launch the backward kernel; returns dqt (B, P, H, C) and dc (B, P, H), and writes dcontext / dx.
std::tuple<Tensor, Tensor> run_backward(const Candidates& cand, const Tensor& qt, const Tensor& c, const Tensor& s,
                                        const Tensor& lse, const Grads& g, int64_t D, double eps, float* dcontext,
                                        void* dx) {
  const Tensor c32 = c.contiguous(), s32 = s.contiguous(), lse32 = lse.contiguous();
  const Problem prob = make_problem(qt, c32, D, eps);
  TORCH_CHECK(s32.sizes() == qt.sizes() && g.ds.sizes() == qt.sizes(), "s and ds: expected (B, P, H, C) = ",
              qt.sizes(), ", got ", s.sizes(), " and ", g.ds.sizes());
  TORCH_CHECK(lse32.sizes() == c32.sizes(), "lse: expected (B, P, H) = ", c32.sizes(), ", got ", lse.sizes());
  for (const Tensor* t : {&g.dattn, &g.dlogits})
    TORCH_CHECK(!t->defined() || (t->dim() == 3 && t->size(0) == prob.B && t->size(1) == prob.P && t->size(2) == D),
                "dattn and dlogits: expected (B, P, D) = (", prob.B, ", ", prob.P, ", ", D, "), got ", t->sizes());
  Tensor dqt = at::empty_like(qt);
  Tensor dc = at::empty_like(c32);
  BackwardIo io;
  io.s = s32.data_ptr<float>();
  io.lse = lse32.data_ptr<float>();
  io.ds = g.ds.data_ptr<float>();
  io.dattn = g.dattn.defined() ? g.dattn.data_ptr<float>() : nullptr;
  io.dlogits = g.dlogits.defined() ? g.dlogits.data_ptr<float>() : nullptr;
  io.dcontext = dcontext;
  io.dx = dx;
  io.dqt = dqt.data_ptr<float>();
  io.dc = dc.data_ptr<float>();
  check_shared(backward_shared_bytes(cand, prob));
  C10_CUDA_CHECK(launch_backward(cand, prob, io, c10::cuda::getCurrentCUDAStream()));
  return {dqt, dc};
}

Outputs source_fwd_cuda(const Tensor& context, const Tensor& geometry, const Tensor& depth_bins, const Tensor& q,
                        const Tensor& w_blocks, const Tensor& c, double eps, double min_depth, double tolerance_px,
                        bool need_attn) {
  const c10::cuda::CUDAGuard guard(context.device());
  check_common(q, w_blocks, c, context.size(0), context.size(1) * context.size(2), context.size(3));
  const SourceInputs in = source_inputs(context, geometry, depth_bins, min_depth, tolerance_px);
  return run_forward(in.cand, q, w_blocks, c, depth_bins.size(1), eps, need_attn);
}

Outputs source_bwd_cuda(const Tensor& context, const Tensor& geometry, const Tensor& depth_bins, const Tensor& q,
                        const Tensor& w_blocks, const Tensor& c, const Tensor& s, const Tensor& lse, const Tensor& ds,
                        const std::optional<Tensor>& dattn, const std::optional<Tensor>& dlogits, double eps,
                        double min_depth, double tolerance_px, bool need_dcontext) {
  const c10::cuda::CUDAGuard guard(context.device());
  check_common(q, w_blocks, c, context.size(0), context.size(1) * context.size(2), context.size(3));
  const SourceInputs in = source_inputs(context, geometry, depth_bins, min_depth, tolerance_px);
  if (need_dcontext) {  // fp32 atomics: the sum's rounding depends on their order
    at::globalContext().alertNotDeterministic("depthformer::cuda_source_attention_bwd (context gradient)");
  }
  Tensor dctx = need_dcontext ? at::zeros(in.context.sizes(), in.context.options().dtype(at::kFloat)) : Tensor();
  const Tensor qt = effective_query(q, w_blocks);
  auto [dqt, dc] = run_backward(in.cand, qt, c, s, lse, incoming(ds, dattn, dlogits), depth_bins.size(1), eps,
                                need_dcontext ? dctx.data_ptr<float>() : nullptr, nullptr);
  auto [dq, dw] = query_grads(q, w_blocks, dqt);
  Tensor dcontext = need_dcontext ? dctx.to(context.scalar_type()) : at::zeros_like(in.context);
  return {dcontext, dq, dw, dc};
}

// --- CandidateVolume -------------------------------------------------------------------------

struct VolumeInputs {
  Tensor x, valid;
  Candidates cand;
};

VolumeInputs volume_inputs(const Tensor& x, const Tensor& valid) {
  TORCH_CHECK(x.dim() == 4, "x: expected (B, P, D, C), got ", x.sizes());
  TORCH_CHECK(valid.dim() == 3 && valid.size(0) == x.size(0) && valid.size(1) == x.size(1) &&
                  valid.size(2) == x.size(2),
              "valid: expected (B, P, D) = ", x.sizes().slice(0, 3), ", got ", valid.sizes());
  TORCH_CHECK(valid.scalar_type() == at::kBool, "valid: expected bool, got ", valid.scalar_type());
  TORCH_CHECK(x.size(2) <= kMaxBins, "D = ", x.size(2), " bins: at most ", kMaxBins);
  VolumeInputs in;
  // The kernels read four channels at a time: unit channel stride, every other stride and the
  // start aligned to four elements; anything else is copied (a tensor of the input's size).
  const int64_t align = 4 * x.element_size();
  const bool ok = x.stride(3) == 1 && x.stride(0) % 4 == 0 && x.stride(1) % 4 == 0 && x.stride(2) % 4 == 0 &&
                  reinterpret_cast<uintptr_t>(x.data_ptr()) % align == 0;
  in.x = ok ? x : x.contiguous();
  if (reinterpret_cast<uintptr_t>(in.x.data_ptr()) % align != 0) in.x = in.x.clone();
  in.valid = valid;
  Candidates& cand = in.cand;
  cand = Candidates{};
  cand.source = false;
  cand.storage = storage_of(x);
  cand.x = in.x.data_ptr();
  cand.sx_b = in.x.stride(0);
  cand.sx_p = in.x.stride(1);
  cand.sx_d = in.x.stride(2);
  cand.valid = in.valid.data_ptr<bool>();
  cand.sv_b = in.valid.stride(0);
  cand.sv_p = in.valid.stride(1);
  cand.sv_d = in.valid.stride(2);
  return in;
}

Outputs volume_fwd_cuda(const Tensor& x, const Tensor& valid, const Tensor& q, const Tensor& w_blocks, const Tensor& c,
                        double eps, bool need_attn) {
  const c10::cuda::CUDAGuard guard(x.device());
  check_common(q, w_blocks, c, x.size(0), x.size(1), x.size(3));
  const VolumeInputs in = volume_inputs(x, valid);
  return run_forward(in.cand, q, w_blocks, c, x.size(2), eps, need_attn);
}

Outputs volume_bwd_cuda(const Tensor& x, const Tensor& valid, const Tensor& q, const Tensor& w_blocks, const Tensor& c,
                        const Tensor& s, const Tensor& lse, const Tensor& ds, const std::optional<Tensor>& dattn,
                        const std::optional<Tensor>& dlogits, double eps, bool need_dx) {
  const c10::cuda::CUDAGuard guard(x.device());
  check_common(q, w_blocks, c, x.size(0), x.size(1), x.size(3));
  const VolumeInputs in = volume_inputs(x, valid);
  Tensor dx = need_dx ? at::empty(x.sizes(), x.options().memory_format(at::MemoryFormat::Contiguous))
                      : at::zeros(x.sizes(), x.options().memory_format(at::MemoryFormat::Contiguous));
  const Tensor qt = effective_query(q, w_blocks);
  auto [dqt, dc] = run_backward(in.cand, qt, c, s, lse, incoming(ds, dattn, dlogits), x.size(2), eps, nullptr,
                                need_dx ? dx.data_ptr() : nullptr);
  auto [dq, dw] = query_grads(q, w_blocks, dqt);
  return {dx, dq, dw, dc};
}

// --- Meta: shapes only -----------------------------------------------------------------------

Outputs meta_forward(const Tensor& q, const Tensor& c, c10::SymInt B, c10::SymInt P, c10::SymInt C, c10::SymInt D,
                     bool need_attn) {
  const auto f32 = q.options().dtype(at::kFloat);
  const c10::SymInt H = c.sym_size(2);
  Tensor s = at::empty_symint({B, P, H, C}, f32);
  Tensor attn = need_attn ? at::empty_symint({B, P, D}, f32) : at::empty({0}, f32);
  Tensor logits = need_attn ? at::empty_symint({B, P, D}, f32) : at::empty({0}, f32);
  Tensor lse = at::empty_symint({B, P, H}, f32);
  return {s, attn, logits, lse};
}

Outputs source_fwd_meta(const Tensor& context, const Tensor& geometry, const Tensor& depth_bins, const Tensor& q,
                        const Tensor& w_blocks, const Tensor& c, double eps, double min_depth, double tolerance_px,
                        bool need_attn) {
  TORCH_CHECK(context.dim() == 4, "context: expected (B, h, w, C) channels-last, got ", context.sym_sizes());
  return meta_forward(q, c, context.sym_size(0), context.sym_size(1) * context.sym_size(2), context.sym_size(3),
                      depth_bins.sym_size(1), need_attn);
}

Outputs volume_fwd_meta(const Tensor& x, const Tensor& valid, const Tensor& q, const Tensor& w_blocks, const Tensor& c,
                        double eps, bool need_attn) {
  TORCH_CHECK(x.dim() == 4, "x: expected (B, P, D, C), got ", x.sym_sizes());
  return meta_forward(q, c, x.sym_size(0), x.sym_size(1), x.sym_size(3), x.sym_size(2), need_attn);
}

Tensor contiguous_like(const Tensor& t) { return at::empty_like(t, at::MemoryFormat::Contiguous); }

Outputs source_bwd_meta(const Tensor& context, const Tensor& geometry, const Tensor& depth_bins, const Tensor& q,
                        const Tensor& w_blocks, const Tensor& c, const Tensor& s, const Tensor& lse, const Tensor& ds,
                        const std::optional<Tensor>& dattn, const std::optional<Tensor>& dlogits, double eps,
                        double min_depth, double tolerance_px, bool need_dcontext) {
  return {contiguous_like(context), contiguous_like(q), contiguous_like(w_blocks), contiguous_like(c)};
}

Outputs volume_bwd_meta(const Tensor& x, const Tensor& valid, const Tensor& q, const Tensor& w_blocks, const Tensor& c,
                        const Tensor& s, const Tensor& lse, const Tensor& ds, const std::optional<Tensor>& dattn,
                        const std::optional<Tensor>& dlogits, double eps, bool need_dx) {
  return {contiguous_like(x), contiguous_like(q), contiguous_like(w_blocks), contiguous_like(c)};
}

}  // namespace
}  // namespace depthformer

TORCH_LIBRARY(depthformer, m) {
  m.def(
      "cuda_source_attention_fwd(Tensor context, Tensor geometry, Tensor depth_bins, Tensor q, Tensor w_blocks, "
      "Tensor c, float eps, float min_depth, float tolerance_px, bool need_attn=True) "
      "-> (Tensor s, Tensor attn, Tensor logits, Tensor lse)");
  m.def(
      "cuda_source_attention_bwd(Tensor context, Tensor geometry, Tensor depth_bins, Tensor q, Tensor w_blocks, "
      "Tensor c, Tensor s, Tensor lse, Tensor ds, Tensor? dattn, Tensor? dlogits, float eps, float min_depth, "
      "float tolerance_px, bool need_dcontext) -> (Tensor dcontext, Tensor dq, Tensor dw_blocks, Tensor dc)");
  m.def(
      "cuda_volume_attention_fwd(Tensor x, Tensor valid, Tensor q, Tensor w_blocks, Tensor c, float eps, "
      "bool need_attn=True) -> (Tensor s, Tensor attn, Tensor logits, Tensor lse)");
  m.def(
      "cuda_volume_attention_bwd(Tensor x, Tensor valid, Tensor q, Tensor w_blocks, Tensor c, Tensor s, Tensor lse, "
      "Tensor ds, Tensor? dattn, Tensor? dlogits, float eps, bool need_dx) "
      "-> (Tensor dx, Tensor dq, Tensor dw_blocks, Tensor dc)");
}

TORCH_LIBRARY_IMPL(depthformer, CUDA, m) {
  m.impl("cuda_source_attention_fwd", &depthformer::source_fwd_cuda);
  m.impl("cuda_source_attention_bwd", &depthformer::source_bwd_cuda);
  m.impl("cuda_volume_attention_fwd", &depthformer::volume_fwd_cuda);
  m.impl("cuda_volume_attention_bwd", &depthformer::volume_bwd_cuda);
}

TORCH_LIBRARY_IMPL(depthformer, Meta, m) {
  m.impl("cuda_source_attention_fwd", &depthformer::source_fwd_meta);
  m.impl("cuda_source_attention_bwd", &depthformer::source_bwd_meta);
  m.impl("cuda_volume_attention_fwd", &depthformer::volume_fwd_meta);
  m.impl("cuda_volume_attention_bwd", &depthformer::volume_bwd_meta);
}
