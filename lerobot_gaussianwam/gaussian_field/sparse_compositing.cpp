// Footprint-sparse front-to-back compositing of depth-sorted 2D Gaussians, on the CPU.
//
// Written by hand: no library composites Gaussians on the CPU (gsplat's
// rasterizer is CUDA-only). The dense renderer (compositing.py) evaluates every
// Gaussian-pixel pair; here each view first lists, for every pixel, the
// Gaussians whose footprint box at the cut log(alpha) > log_alpha_cut holds it
// (in front-to-back order, since Gaussians come sorted), and only those pairs
// are evaluated, forward and backward, in one pass per pixel. The lists hold,
// row by row, the columns inside each ellipse (plus 1e-3 px); the exact test
// on every listed pair decides.
//
// Per pixel p and listed Gaussian i (front to back):
//   l_i = log_opacity_i - 0.5 d^T Conic_i d,  d = (u_p - mx_i, v_p - my_i)
//   alpha_i = exp(l_i),  w_i = alpha_i T_i,  T_{i+1} = T_i (1 - alpha_i)
//   out_p = sum_i w_i [feature_i, depth_i, 1]
// Pairs with l_i <= log_alpha_cut are skipped (the dense path keeps them).
// Backward, with g_i = grad_out_p . [feature_i, depth_i, 1]:
//   dLoss/dl_i = g_i w_i - alpha_i / (1 - alpha_i) sum_{k>i} g_k w_k
// where the suffix sum is grad_out_p . out_p minus the running prefix sum, so
// one forward-order pass suffices. Pixel coordinates are relative to the image
// centre (u = x + 0.5 - W/2), like the means.
//
// Tensors (contiguous): means2d [B, V, N, 2], conics [B, V, N, 3] (a, b, c of
// the inverse 2D covariance), log_opacity [B, V, N], depth [B, V, N], all in
// each view's front-to-back order; order [B, V, N] int64, the index into
// features [B, M, C] of each sorted entry (M >= N). Samples run in parallel (torch's
// intra-op threads); each sample's views run in one thread, so the feature
// gradients of a sample need no atomics.

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr int64_t kAnyChannels = 0;  // template argument: the channel count is a run-time value

template <typename scalar_t>
struct View {
  const scalar_t* means2d;      // [N, 2]
  const scalar_t* conics;       // [N, 3]
  const scalar_t* log_opacity;  // [N]
  const scalar_t* depth;        // [N]
  const int64_t* index;         // [N] row of each entry in the sample's features
  int64_t n;
};

struct PixelLists {
  std::vector<int32_t> offsets;  // [P + 1]
  std::vector<int32_t> entries;  // sorted-view Gaussian indices, pixel after pixel, front to back
  std::vector<int32_t> spans;    // [N, H, 2] first and last listed column of each Gaussian's rows
};

// Per-thread scratch of one pixel's list.
template <typename scalar_t>
struct PixelScratch {
  std::vector<scalar_t> alpha, dx, dy;
  void reserve(int64_t n) {
    alpha.resize(n), dx.resize(n), dy.resize(n);
  }
};

// exp(x) for x in [-87, 0], ~1 ulp: 2^k e^r with |r| <= ln2 / 2 and a degree-7 Taylor polynomial.
// Written out (rather than std::exp) so that the loop over a pixel's list vectorises.
inline float exp_nonpositive(float x) {
  x = std::max(x, -87.0f);
  const float k = std::nearbyint(x * 1.44269504088896341f);
  const float r = (x - k * 0.693359375f) - k * -2.12194440e-4f;
  float poly = 1.0f / 5040.0f;
  poly = poly * r + 1.0f / 720.0f;
  poly = poly * r + 1.0f / 120.0f;
  poly = poly * r + 1.0f / 24.0f;
  poly = poly * r + 1.0f / 6.0f;
  poly = poly * r + 0.5f;
  poly = poly * r + 1.0f;
  poly = poly * r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return poly * scale;
}

inline double exp_nonpositive(double x) {
  return std::exp(x);
}

// Columns x whose centre u = x + 0.5 - W / 2 lies in [lo, hi], clipped to the image.
inline void listed_columns(double lo, double hi, int64_t width, int32_t& first, int32_t& last) {
  const double offset = 0.5 * static_cast<double>(width) - 0.5;
  first = static_cast<int32_t>(std::min(std::max(std::ceil(lo + offset), 0.0), static_cast<double>(width)));
  last = static_cast<int32_t>(std::max(std::min(std::floor(hi + offset), static_cast<double>(width - 1)), -1.0));
}

// Lists every pixel inside the ellipse log_opacity - 0.5 d^T Conic d > cut of every Gaussian.
// Row y (dy from the centre) holds the columns dx with a dx^2 + 2 b dy dx + c dy^2 < r2,
// r2 = 2 (log_opacity - cut): dx = (-b dy +- sqrt(a r2 - det dy^2)) / a. A Gaussian whose
// ellipse cannot be computed (non-finite or degenerate) lists every pixel, so NaN still
// reaches the output as in the dense path.
template <typename scalar_t>
void build_lists(const View<scalar_t>& view, int64_t width, int64_t height, double cut, PixelLists& lists) {
  const int64_t pixels = width * height, n = view.n;
  lists.offsets.assign(pixels + 1, 0);
  lists.spans.assign(2 * n * height, 0);
  for (int64_t i = 0; i < n; ++i) {
    int32_t* span = &lists.spans[2 * i * height];
    for (int64_t y = 0; y < height; ++y) span[2 * y] = 1, span[2 * y + 1] = 0;
    const double lo = view.log_opacity[i];
    if (lo <= cut) continue;
    const double a = view.conics[3 * i], b = view.conics[3 * i + 1], c = view.conics[3 * i + 2];
    const double mx = view.means2d[2 * i], my = view.means2d[2 * i + 1];
    const double r2 = 2.0 * (lo - cut), det = a * c - b * b;
    const bool usable = det > 0 && a > 0 && std::isfinite(det) && std::isfinite(r2) && std::isfinite(mx) && std::isfinite(my);
    for (int64_t y = 0; y < height; ++y) {
      if (!usable) {
        span[2 * y] = 0, span[2 * y + 1] = static_cast<int32_t>(width - 1);
      } else {
        const double dy = static_cast<double>(y) + 0.5 - 0.5 * static_cast<double>(height) - my;
        const double disc = a * r2 - det * dy * dy;
        if (disc < 0) continue;
        const double centre = mx - b * dy / a, half = std::sqrt(disc) / a + 1e-3;
        listed_columns(centre - half, centre + half, width, span[2 * y], span[2 * y + 1]);
      }
      for (int64_t x = span[2 * y]; x <= span[2 * y + 1]; ++x) ++lists.offsets[y * width + x + 1];
    }
  }
  for (int64_t p = 0; p < pixels; ++p) lists.offsets[p + 1] += lists.offsets[p];
  lists.entries.resize(lists.offsets[pixels]);
  std::vector<int32_t> cursor(lists.offsets.begin(), lists.offsets.end() - 1);
  for (int64_t i = 0; i < n; ++i) {
    const int32_t* span = &lists.spans[2 * i * height];
    for (int64_t y = 0; y < height; ++y)
      for (int64_t x = span[2 * y]; x <= span[2 * y + 1]; ++x) lists.entries[cursor[y * width + x]++] = static_cast<int32_t>(i);
  }
}

// alpha of each listed pair of pixel (u, v), 0 at or below the cut (NaN stays NaN), and its offsets.
template <typename scalar_t>
void pixel_alphas(const View<scalar_t>& view, const int32_t* entries, int64_t count, scalar_t u, scalar_t v, double cut,
                  PixelScratch<scalar_t>& scratch) {
  scalar_t* alpha = scratch.alpha.data();
  scalar_t* dxs = scratch.dx.data();
  scalar_t* dys = scratch.dy.data();
  for (int64_t j = 0; j < count; ++j) {
    const int64_t i = entries[j];
    const scalar_t dx = u - view.means2d[2 * i], dy = v - view.means2d[2 * i + 1];
    const scalar_t* q = view.conics + 3 * i;
    dxs[j] = dx, dys[j] = dy;
    alpha[j] = view.log_opacity[i] - (scalar_t(0.5) * q[0] * dx * dx + q[1] * dx * dy + scalar_t(0.5) * q[2] * dy * dy);
  }
  const scalar_t threshold = static_cast<scalar_t>(cut);
  for (int64_t j = 0; j < count; ++j) {
    const scalar_t l = alpha[j], e = exp_nonpositive(l);
    alpha[j] = l > threshold ? e : (l <= threshold ? scalar_t(0) : l);
  }
}

// Dot product in kLanes independent partial sums: a single running sum is a chain of
// dependent adds the compiler may not reorder (no -ffast-math), so it would not vectorise.
template <typename scalar_t>
inline scalar_t dot(const scalar_t* x, const scalar_t* y, int64_t size) {
  constexpr int64_t kLanes = 16;
  scalar_t partial[kLanes] = {};
  int64_t c = 0;
  for (; c + kLanes <= size; c += kLanes)
    for (int64_t k = 0; k < kLanes; ++k) partial[k] += x[c + k] * y[c + k];
  for (; c < size; ++c) partial[0] += x[c] * y[c];
  scalar_t sum = 0;
  for (int64_t k = 0; k < kLanes; ++k) sum += partial[k];
  return sum;
}

template <typename scalar_t, int64_t kChannels>
void composite_view(const View<scalar_t>& view, const scalar_t* feats, int64_t channels, int64_t width, int64_t height,
                    double cut, const PixelLists& lists, PixelScratch<scalar_t>& scratch, scalar_t* out) {
  const int64_t num_channels = kChannels == kAnyChannels ? channels : kChannels, stride = num_channels + 2;
  std::vector<scalar_t> accumulated(num_channels);
  for (int64_t p = 0; p < width * height; ++p) {
    const int32_t* entries = lists.entries.data() + lists.offsets[p];
    const int64_t count = lists.offsets[p + 1] - lists.offsets[p];
    const scalar_t u = scalar_t(p % width) + scalar_t(0.5 - 0.5 * width);
    const scalar_t v = scalar_t(p / width) + scalar_t(0.5 - 0.5 * height);
    pixel_alphas(view, entries, count, u, v, cut, scratch);
    scalar_t* acc = accumulated.data();
    std::fill(acc, acc + num_channels, scalar_t(0));
    scalar_t transmittance = 1, acc_depth = 0, coverage = 0;
    for (int64_t j = 0; j < count; ++j) {
      const scalar_t alpha = scratch.alpha[j], w = alpha * transmittance;
      transmittance *= scalar_t(1) - alpha;
      const int64_t i = entries[j];
      const scalar_t* f = feats + view.index[i] * num_channels;
      for (int64_t c = 0; c < num_channels; ++c) acc[c] += w * f[c];
      acc_depth += w * view.depth[i];
      coverage += w;
    }
    scalar_t* o = out + p * stride;
    std::copy(acc, acc + num_channels, o);
    o[num_channels] = acc_depth, o[num_channels + 1] = coverage;
  }
}

// grads: [N, 7] per sorted Gaussian: mx, my, a, b, c, log_opacity, depth.
template <typename scalar_t, int64_t kChannels>
void composite_view_backward(const View<scalar_t>& view, const scalar_t* feats, int64_t channels, int64_t width,
                             int64_t height, double cut, const scalar_t* grad, const scalar_t* out,
                             const int32_t* offsets, const int32_t* all_entries, PixelScratch<scalar_t>& scratch,
                             double* grads, scalar_t* grad_feats) {
  const int64_t num_channels = kChannels == kAnyChannels ? channels : kChannels, stride = num_channels + 2;
  for (int64_t p = 0; p < width * height; ++p) {
    const int32_t* entries = all_entries + offsets[p];
    const int64_t count = offsets[p + 1] - offsets[p];
    const scalar_t u = scalar_t(p % width) + scalar_t(0.5 - 0.5 * width);
    const scalar_t v = scalar_t(p / width) + scalar_t(0.5 - 0.5 * height);
    pixel_alphas(view, entries, count, u, v, cut, scratch);
    const scalar_t* g = grad + p * stride;
    const scalar_t* o = out + p * stride;
    double total = 0;  // sum over the pixel's pairs of g_k w_k = grad_out . out
    for (int64_t c = 0; c < stride; ++c) total += double(g[c]) * double(o[c]);
    double prefix = 0;
    scalar_t transmittance = 1;
    for (int64_t j = 0; j < count; ++j) {
      const scalar_t alpha = scratch.alpha[j], w = alpha * transmittance;
      transmittance *= scalar_t(1) - alpha;
      const int64_t i = entries[j];
      const scalar_t* f = feats + view.index[i] * num_channels;
      const scalar_t value_grad = dot(g, f, num_channels);
      const double gw = double(value_grad + g[num_channels] * view.depth[i] + g[num_channels + 1]) * double(w);
      prefix += gw;
      const double dl = gw - double(alpha) / (1.0 - double(alpha)) * (total - prefix);
      const double dx = scratch.dx[j], dy = scratch.dy[j];
      const scalar_t* q = view.conics + 3 * i;
      double* gi = grads + 7 * i;
      gi[0] += (double(q[0]) * dx + double(q[1]) * dy) * dl;
      gi[1] += (double(q[1]) * dx + double(q[2]) * dy) * dl;
      gi[2] -= 0.5 * dx * dx * dl;
      gi[3] -= dx * dy * dl;
      gi[4] -= 0.5 * dy * dy * dl;
      gi[5] += dl;
      gi[6] += double(w) * g[num_channels];
      if (grad_feats != nullptr) {
        scalar_t* gf = grad_feats + view.index[i] * num_channels;
        for (int64_t c = 0; c < num_channels; ++c) gf[c] += w * g[c];
      }
    }
  }
}

void check_inputs(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& log_opacity,
                  const at::Tensor& depth, const at::Tensor& features, const at::Tensor& order) {
  TORCH_CHECK(means2d.dim() == 4 && means2d.size(3) == 2, "means2d must be [B, V, N, 2], got ", means2d.sizes());
  const auto b = means2d.size(0), v = means2d.size(1), n = means2d.size(2);
  TORCH_CHECK(conics.sizes() == at::IntArrayRef({b, v, n, 3}), "conics must be [B, V, N, 3], got ", conics.sizes());
  TORCH_CHECK(log_opacity.sizes() == at::IntArrayRef({b, v, n}), "log_opacity must be [B, V, N], got ", log_opacity.sizes());
  TORCH_CHECK(depth.sizes() == at::IntArrayRef({b, v, n}), "depth must be [B, V, N], got ", depth.sizes());
  TORCH_CHECK(order.sizes() == at::IntArrayRef({b, v, n}) && order.scalar_type() == at::kLong,
              "order must be int64 [B, V, N], got ", order.scalar_type(), " ", order.sizes());
  TORCH_CHECK(features.dim() == 3 && features.size(0) == b, "features must be [B, M, C], got ", features.sizes());
  for (const auto* t : {&means2d, &conics, &log_opacity, &depth, &features}) {
    TORCH_CHECK(t->device().is_cpu(), "the sparse compositor runs on the CPU");
    TORCH_CHECK(t->scalar_type() == means2d.scalar_type(), "all inputs must share one dtype");
  }
}

template <typename scalar_t>
View<scalar_t> view_of(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& log_opacity,
                       const at::Tensor& depth, const at::Tensor& order, int64_t view) {
  const int64_t n = means2d.size(2);
  return {means2d.data_ptr<scalar_t>() + view * n * 2, conics.data_ptr<scalar_t>() + view * n * 3,
          log_opacity.data_ptr<scalar_t>() + view * n, depth.data_ptr<scalar_t>() + view * n,
          order.data_ptr<int64_t>() + view * n, n};
}

// Returns out [B, V, P, C + 2] and the pixel lists, for the backward: offsets [B, V, P + 1]
// int32 (within the view's entries), first [B, V] int64 (where the view's entries start)
// and entries [sum of list lengths] int32.
std::vector<at::Tensor> composite_forward(const at::Tensor& means2d_in, const at::Tensor& conics_in,
                                          const at::Tensor& log_opacity_in, const at::Tensor& depth_in,
                                          const at::Tensor& features_in, const at::Tensor& order_in, int64_t width,
                                          int64_t height, double log_alpha_cut) {
  check_inputs(means2d_in, conics_in, log_opacity_in, depth_in, features_in, order_in);
  const auto means2d = means2d_in.contiguous(), conics = conics_in.contiguous(), log_opacity = log_opacity_in.contiguous();
  const auto depth = depth_in.contiguous(), features = features_in.contiguous(), order = order_in.contiguous();
  const int64_t batch = means2d.size(0), views = means2d.size(1), channels = features.size(2);
  const int64_t pixels = width * height, stride = channels + 2;
  auto out = at::empty({batch, views, pixels, stride}, means2d.options());
  auto offsets = at::empty({batch, views, pixels + 1}, at::kInt);
  std::vector<std::vector<int32_t>> entries(batch * views);
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_forward", [&] {
    at::parallel_for(0, batch, 1, [&](int64_t first, int64_t last) {
      PixelLists lists;
      PixelScratch<scalar_t> scratch;
      scratch.reserve(means2d.size(2));
      for (int64_t b = first; b < last; ++b) {
        const scalar_t* feats = features.data_ptr<scalar_t>() + b * features.size(1) * channels;
        for (int64_t v = 0; v < views; ++v) {
          const int64_t index = b * views + v;
          const auto view = view_of<scalar_t>(means2d, conics, log_opacity, depth, order, index);
          scalar_t* view_out = out.data_ptr<scalar_t>() + index * pixels * stride;
          build_lists(view, width, height, log_alpha_cut, lists);
          if (channels == 64)
            composite_view<scalar_t, 64>(view, feats, channels, width, height, log_alpha_cut, lists, scratch, view_out);
          else
            composite_view<scalar_t, kAnyChannels>(view, feats, channels, width, height, log_alpha_cut, lists, scratch, view_out);
          std::copy(lists.offsets.begin(), lists.offsets.end(), offsets.data_ptr<int32_t>() + index * (pixels + 1));
          entries[index] = lists.entries;
        }
      }
    });
  });
  auto first = at::empty({batch, views}, at::kLong);
  int64_t total = 0;
  for (int64_t index = 0; index < batch * views; ++index) {
    first.data_ptr<int64_t>()[index] = total;
    total += static_cast<int64_t>(entries[index].size());
  }
  auto all_entries = at::empty({total}, at::kInt);
  for (int64_t index = 0; index < batch * views; ++index)
    std::copy(entries[index].begin(), entries[index].end(), all_entries.data_ptr<int32_t>() + first.data_ptr<int64_t>()[index]);
  return {out, offsets, first, all_entries};
}

std::vector<at::Tensor> composite_backward(const at::Tensor& grad_out_in, const at::Tensor& out_in,
                                           const at::Tensor& offsets, const at::Tensor& first_entry,
                                           const at::Tensor& entries, const at::Tensor& means2d_in,
                                           const at::Tensor& conics_in, const at::Tensor& log_opacity_in,
                                           const at::Tensor& depth_in, const at::Tensor& features_in,
                                           const at::Tensor& order_in, int64_t width, int64_t height,
                                           double log_alpha_cut, bool features_grad) {
  check_inputs(means2d_in, conics_in, log_opacity_in, depth_in, features_in, order_in);
  const auto means2d = means2d_in.contiguous(), conics = conics_in.contiguous(), log_opacity = log_opacity_in.contiguous();
  const auto depth = depth_in.contiguous(), features = features_in.contiguous(), order = order_in.contiguous();
  const auto grad_out = grad_out_in.contiguous(), out = out_in.contiguous();
  const int64_t batch = means2d.size(0), views = means2d.size(1), n = means2d.size(2), channels = features.size(2);
  const int64_t pixels = width * height, stride = channels + 2;
  TORCH_CHECK(grad_out.sizes() == at::IntArrayRef({batch, views, pixels, stride}) && out.sizes() == grad_out.sizes(),
              "grad_out and out must be [B, V, P, C + 2], got ", grad_out.sizes(), " and ", out.sizes());
  TORCH_CHECK(offsets.sizes() == at::IntArrayRef({batch, views, pixels + 1}) && offsets.scalar_type() == at::kInt &&
                  offsets.is_contiguous() && first_entry.sizes() == at::IntArrayRef({batch, views}) &&
                  entries.scalar_type() == at::kInt && entries.is_contiguous(),
              "offsets, first_entry and entries must be composite_forward's lists");
  auto grad_means2d = at::empty_like(means2d), grad_conics = at::empty_like(conics);
  auto grad_log_opacity = at::empty_like(log_opacity), grad_depth = at::empty_like(depth);
  auto grad_features = features_grad ? at::zeros_like(features) : at::empty({0}, features.options());
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_backward", [&] {
    at::parallel_for(0, batch, 1, [&](int64_t first, int64_t last) {
      PixelScratch<scalar_t> scratch;
      scratch.reserve(n);
      std::vector<double> grads;
      for (int64_t b = first; b < last; ++b) {
        const scalar_t* feats = features.data_ptr<scalar_t>() + b * features.size(1) * channels;
        scalar_t* grad_feats = features_grad ? grad_features.data_ptr<scalar_t>() + b * features.size(1) * channels : nullptr;
        for (int64_t v = 0; v < views; ++v) {
          const int64_t index = b * views + v;
          const auto view = view_of<scalar_t>(means2d, conics, log_opacity, depth, order, index);
          const scalar_t* view_out = out.data_ptr<scalar_t>() + index * pixels * stride;
          const scalar_t* view_grad = grad_out.data_ptr<scalar_t>() + index * pixels * stride;
          const int32_t* view_offsets = offsets.data_ptr<int32_t>() + index * (pixels + 1);
          const int32_t* view_entries = entries.data_ptr<int32_t>() + first_entry.data_ptr<int64_t>()[index];
          grads.assign(7 * n, 0.0);
          if (channels == 64)
            composite_view_backward<scalar_t, 64>(view, feats, channels, width, height, log_alpha_cut, view_grad, view_out,
                                                  view_offsets, view_entries, scratch, grads.data(), grad_feats);
          else
            composite_view_backward<scalar_t, kAnyChannels>(view, feats, channels, width, height, log_alpha_cut, view_grad,
                                                            view_out, view_offsets, view_entries, scratch, grads.data(),
                                                            grad_feats);
          scalar_t* gm = grad_means2d.data_ptr<scalar_t>() + index * n * 2;
          scalar_t* gc = grad_conics.data_ptr<scalar_t>() + index * n * 3;
          scalar_t* glo = grad_log_opacity.data_ptr<scalar_t>() + index * n;
          scalar_t* gz = grad_depth.data_ptr<scalar_t>() + index * n;
          for (int64_t i = 0; i < n; ++i) {
            const double* gi = &grads[7 * i];
            gm[2 * i] = gi[0], gm[2 * i + 1] = gi[1];
            gc[3 * i] = gi[2], gc[3 * i + 1] = gi[3], gc[3 * i + 2] = gi[4];
            glo[i] = gi[5], gz[i] = gi[6];
          }
        }
      }
    });
  });
  return {grad_means2d, grad_conics, grad_log_opacity, grad_depth, grad_features};
}

}  // namespace

TORCH_LIBRARY(gaussianwam_sparse, m) {
  m.def("composite_forward(Tensor means2d, Tensor conics, Tensor log_opacity, Tensor depth, Tensor features, "
        "Tensor order, int width, int height, float log_alpha_cut) -> Tensor[]");
  m.def("composite_backward(Tensor grad_out, Tensor out, Tensor offsets, Tensor first_entry, Tensor entries, Tensor means2d, Tensor conics, Tensor log_opacity, "
        "Tensor depth, Tensor features, Tensor order, int width, int height, float log_alpha_cut, "
        "bool features_grad) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(gaussianwam_sparse, CPU, m) {
  m.impl("composite_forward", composite_forward);
  m.impl("composite_backward", composite_backward);
}
