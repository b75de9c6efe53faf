// Gaussian splatting on the CPU: the EWA projection and footprint-sparse
// front-to-back compositing, each with its hand-derived backward.
//
// Written by hand: no library splats Gaussians on the CPU (gsplat's rasterizer
// is CUDA-only). renderer.py's project_gaussians and compositing.py's dense
// compositor are the reference these are tested against; the conventions are
// theirs (and gsplat's): (w, x, y, z) quaternions, camera-from-world viewmats,
// pixel centres at x + 0.5, an eps2d low-pass on the 2D covariance, the
// Jacobian taken at x/z, y/z clamped to the image plus 30% of the tangent of
// half the field of view.
//
// Projection, per sample b, view v, Gaussian n: p = R mean + t, A = R Rq S,
// z = max(p_z, near), J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]],
// Sigma2d = (J A)(J A)^T + eps2d I, conic = Sigma2d^-1 as (a, b, c),
// means2d = (fx p_x / z + cx, fy p_y / z + cy), depth = p_z.
//
// Compositing: each view first lists, for every pixel, the Gaussians whose
// ellipse log(alpha) > log_alpha_cut holds it (row by row, the columns inside
// the ellipse plus 1e-3 px; the exact test on every listed pair decides), in
// the view's front-to-back order, and only those pairs are evaluated. Per pixel
// p and listed Gaussian i:
//   l_i = log_opacity_i - 0.5 d^T Conic_i d,  d = (u_p - mx_i, v_p - my_i)
//   alpha_i = exp(l_i),  w_i = alpha_i T_i,  T_{i+1} = T_i (1 - alpha_i)
//   out_p = sum_i w_i [feature_i, depth_i, 1]
// Backward, with g_i = grad_out_p . [feature_i, depth_i, 1]:
//   dLoss/dl_i = g_i w_i - alpha_i / (1 - alpha_i) sum_{k>i} g_k w_k
// where the suffix sum is grad_out_p . out_p minus the running prefix sum, so
// one forward-order pass suffices.
//
// Compositing tensors (contiguous): means2d [B, V, N, 2] pixel coordinates,
// conics [B, V, N, 3], depth [B, V, N], log_opacity [B, N], features [B, N, C],
// all in the samples' own order; visible [B, V, N] bool, what each view draws
// (front to back by depth, ties by index, sorted here). Samples run in
// parallel (torch's intra-op threads); a sample's views run in one thread, so
// the per-sample gradients need no atomics.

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
  const scalar_t* means2d;      // [N, 2] pixel coordinates
  const scalar_t* conics;       // [N, 3]
  const scalar_t* log_opacity;  // [N] (the sample's)
  const scalar_t* depth;        // [N]
  const int64_t* order;         // [count] the drawn Gaussians, front to back (forward only)
  int64_t count;
};

struct PixelLists {
  std::vector<int32_t> offsets;  // [P + 1]
  std::vector<int32_t> entries;  // Gaussian indices, pixel after pixel, front to back
  std::vector<int32_t> spans;    // [count, H, 2] first and last listed column of each drawn Gaussian's rows
};

// Per-thread scratch of one pixel's list.
template <typename scalar_t>
struct PixelScratch {
  std::vector<scalar_t> alpha, odds, dx, dy;  // [n] of a pixel's pairs; odds = alpha / (1 - alpha)
  std::vector<scalar_t> grad_sums, sums;      // [C + 2] a normalised pixel's gradient and output as sums
  void reserve(int64_t n, int64_t stride) {
    alpha.resize(n), odds.resize(n), dx.resize(n), dy.resize(n);
    grad_sums.resize(stride), sums.resize(stride);
  }
};

// Coverage below this does not divide the sums (as the dense path's clamp).
constexpr double kMinCoverage = 1e-12;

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

// Columns x whose centre u = x + 0.5 lies in [lo, hi], clipped to the image.
inline void listed_columns(double lo, double hi, int64_t width, int32_t& first, int32_t& last) {
  first = static_cast<int32_t>(std::min(std::max(std::ceil(lo - 0.5), 0.0), static_cast<double>(width)));
  last = static_cast<int32_t>(std::max(std::min(std::floor(hi - 0.5), static_cast<double>(width - 1)), -1.0));
}

// Lists every pixel inside the ellipse log_opacity - 0.5 d^T Conic d > cut of every Gaussian.
// Row y (dy from the centre) holds the columns dx with a dx^2 + 2 b dy dx + c dy^2 < r2,
// r2 = 2 (log_opacity - cut): dx = (-b dy +- sqrt(a r2 - det dy^2)) / a. A Gaussian whose
// ellipse cannot be computed (non-finite or degenerate) lists every pixel, so NaN still
// reaches the output as in the dense path.
template <typename scalar_t>
void build_lists(const View<scalar_t>& view, int64_t width, int64_t height, double cut, PixelLists& lists) {
  const int64_t pixels = width * height, n = view.count;
  lists.offsets.assign(pixels + 1, 0);
  lists.spans.assign(2 * n * height, 0);
  for (int64_t j = 0; j < n; ++j) {
    const int64_t i = view.order[j];
    int32_t* span = &lists.spans[2 * j * height];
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
        const double dy = static_cast<double>(y) + 0.5 - my;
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
  for (int64_t j = 0; j < n; ++j) {
    const int32_t* span = &lists.spans[2 * j * height];
    const auto i = static_cast<int32_t>(view.order[j]);
    for (int64_t y = 0; y < height; ++y)
      for (int64_t x = span[2 * y]; x <= span[2 * y + 1]; ++x) lists.entries[cursor[y * width + x]++] = i;
  }
}

// alpha of each listed pair of pixel (u, v), 0 at or below the cut (NaN stays NaN), its offsets
// and (for the backward) its odds.
template <typename scalar_t>
void pixel_alphas(const View<scalar_t>& view, const int32_t* entries, int64_t count, scalar_t u, scalar_t v, double cut,
                  PixelScratch<scalar_t>& scratch, bool with_odds) {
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
  if (with_odds) {
    scalar_t* odds = scratch.odds.data();
    for (int64_t j = 0; j < count; ++j) odds[j] = alpha[j] / (scalar_t(1) - alpha[j]);
  }
}

// Dot product accumulated in acc_t over kLanes independent partial sums: a single running
// sum is a chain of dependent adds the compiler may not reorder (no -ffast-math), so it
// would not vectorise.
template <typename acc_t, int64_t kLanes, typename scalar_t>
inline acc_t lane_dot(const scalar_t* x, const scalar_t* y, int64_t size) {
  acc_t partial[kLanes] = {};
  int64_t c = 0;
  for (; c + kLanes <= size; c += kLanes)
    for (int64_t k = 0; k < kLanes; ++k) partial[k] += acc_t(x[c + k]) * acc_t(y[c + k]);
  for (; c < size; ++c) partial[0] += acc_t(x[c]) * acc_t(y[c]);
  acc_t sum = 0;
  for (int64_t k = 0; k < kLanes; ++k) sum += partial[k];
  return sum;
}

template <typename scalar_t, int64_t kChannels>
void composite_view(const View<scalar_t>& view, const scalar_t* feats, int64_t channels, int64_t width, int64_t height,
                    double cut, bool normalise, const PixelLists& lists, PixelScratch<scalar_t>& scratch, scalar_t* out) {
  const int64_t num_channels = kChannels == kAnyChannels ? channels : kChannels, stride = num_channels + 2;
  std::vector<scalar_t> accumulated(num_channels);
  for (int64_t p = 0; p < width * height; ++p) {
    const int32_t* entries = lists.entries.data() + lists.offsets[p];
    const int64_t count = lists.offsets[p + 1] - lists.offsets[p];
    const scalar_t u = scalar_t(p % width) + scalar_t(0.5);
    const scalar_t v = scalar_t(p / width) + scalar_t(0.5);
    pixel_alphas(view, entries, count, u, v, cut, scratch, false);
    scalar_t* acc = accumulated.data();
    std::fill(acc, acc + num_channels, scalar_t(0));
    scalar_t transmittance = 1, acc_depth = 0, coverage = 0;
    for (int64_t j = 0; j < count; ++j) {
      const scalar_t alpha = scratch.alpha[j], w = alpha * transmittance;
      transmittance *= scalar_t(1) - alpha;
      const int64_t i = entries[j];
      const scalar_t* f = feats + i * num_channels;
      for (int64_t c = 0; c < num_channels; ++c) acc[c] += w * f[c];
      acc_depth += w * view.depth[i];
      coverage += w;
    }
    scalar_t* o = out + p * stride;
    const scalar_t divisor = normalise ? std::max(coverage, static_cast<scalar_t>(kMinCoverage)) : scalar_t(1);
    for (int64_t c = 0; c < num_channels; ++c) o[c] = acc[c] / divisor;
    o[num_channels] = acc_depth / divisor, o[num_channels + 1] = coverage;
  }
}

// grads: [N, 7] per sorted Gaussian: mx, my, a, b, c, log_opacity, depth.
template <typename scalar_t, int64_t kChannels>
void composite_view_backward(const View<scalar_t>& view, const scalar_t* feats, int64_t channels, int64_t width,
                             int64_t height, double cut, bool normalised, const scalar_t* grad, const scalar_t* out,
                             const int32_t* offsets, const int32_t* all_entries, PixelScratch<scalar_t>& scratch,
                             double* grads, scalar_t* grad_feats) {
  const int64_t num_channels = kChannels == kAnyChannels ? channels : kChannels, stride = num_channels + 2;
  for (int64_t p = 0; p < width * height; ++p) {
    const int32_t* entries = all_entries + offsets[p];
    const int64_t count = offsets[p + 1] - offsets[p];
    const scalar_t u = scalar_t(p % width) + scalar_t(0.5);
    const scalar_t v = scalar_t(p / width) + scalar_t(0.5);
    pixel_alphas(view, entries, count, u, v, cut, scratch, true);
    const scalar_t* g = grad + p * stride;
    const scalar_t* o = out + p * stride;
    if (normalised) {  // back to the sums: n_k = s_k / max(A, eps), so dn_k/ds_k = 1 / max(A, eps), dn_k/dA = -n_k / A
      const scalar_t coverage = o[num_channels + 1];
      const scalar_t divisor = std::max(coverage, static_cast<scalar_t>(kMinCoverage));
      scalar_t* gs = scratch.grad_sums.data();
      scalar_t* sums = scratch.sums.data();
      double along = 0;
      for (int64_t c = 0; c <= num_channels; ++c) {
        gs[c] = g[c] / divisor, sums[c] = o[c] * divisor;
        along += double(g[c]) * double(o[c]);
      }
      gs[num_channels + 1] = g[num_channels + 1] - (coverage > kMinCoverage ? static_cast<scalar_t>(along / divisor) : scalar_t(0));
      sums[num_channels + 1] = coverage;
      g = gs, o = sums;
    }
    const double total = lane_dot<double, 8>(g, o, stride);  // sum over the pixel's pairs of g_k w_k = grad_out . out
    double prefix = 0;
    scalar_t transmittance = 1;
    for (int64_t j = 0; j < count; ++j) {
      const scalar_t alpha = scratch.alpha[j], w = alpha * transmittance;
      transmittance *= scalar_t(1) - alpha;
      const int64_t i = entries[j];
      const scalar_t* f = feats + i * num_channels;
      const scalar_t value_grad = lane_dot<scalar_t, 16>(g, f, num_channels);
      const double gw = double(value_grad + g[num_channels] * view.depth[i] + g[num_channels + 1]) * double(w);
      prefix += gw;
      const double dl = gw - double(scratch.odds[j]) * (total - prefix);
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
        scalar_t* gf = grad_feats + i * num_channels;
        for (int64_t c = 0; c < num_channels; ++c) gf[c] += w * g[c];
      }
    }
  }
}

// ---------------------------------------------------------------------------
// Projection

struct Camera {
  double rotation[9], translation[3], fx, fy, cx, cy;
};

template <typename scalar_t>
Camera camera_of(const scalar_t* viewmat /*[3, 4]*/, const scalar_t* intrinsics /*[3, 3]*/) {
  Camera camera;
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 3; ++c) camera.rotation[3 * r + c] = viewmat[4 * r + c];
    camera.translation[r] = viewmat[4 * r + 3];
  }
  camera.fx = intrinsics[0], camera.fy = intrinsics[4], camera.cx = intrinsics[2], camera.cy = intrinsics[5];
  return camera;
}

// Rotation of the normalised quaternion (w, x, y, z), row-major.
inline void quat_rotation(const double* q, double norm, double* rot) {
  const double w = q[0] / norm, x = q[1] / norm, y = q[2] / norm, z = q[3] / norm;
  rot[0] = 1 - 2 * (y * y + z * z), rot[1] = 2 * (x * y - w * z), rot[2] = 2 * (x * z + w * y);
  rot[3] = 2 * (x * y + w * z), rot[4] = 1 - 2 * (x * x + z * z), rot[5] = 2 * (y * z - w * x);
  rot[6] = 2 * (x * z - w * y), rot[7] = 2 * (y * z + w * x), rot[8] = 1 - 2 * (x * x + y * y);
}

// Everything the forward computes for one Gaussian in one view, kept for the backward.
struct Projected {
  double cam[3], axes[9], z, x_over_z, y_over_z, tx, ty, row_x[3], row_y[3], sxx, syy, sxy, det;
  bool tx_inside, ty_inside, z_above_near;
};

inline void project_one(const Camera& cam, const double* mean, const double* rot_q, const double* scale, int64_t width,
                        int64_t height, double near_plane, double eps2d, Projected& out) {
  const double* r = cam.rotation;
  for (int i = 0; i < 3; ++i) {
    out.cam[i] = r[3 * i] * mean[0] + r[3 * i + 1] * mean[1] + r[3 * i + 2] * mean[2] + cam.translation[i];
    for (int k = 0; k < 3; ++k)
      out.axes[3 * i + k] = (r[3 * i] * rot_q[k] + r[3 * i + 1] * rot_q[3 + k] + r[3 * i + 2] * rot_q[6 + k]) * scale[k];
  }
  out.z_above_near = out.cam[2] >= near_plane;  // torch's clamp passes the gradient at the bound
  out.z = std::max(out.cam[2], near_plane);
  out.x_over_z = out.cam[0] / out.z, out.y_over_z = out.cam[1] / out.z;
  const double margin_x = 0.15 * width / cam.fx, margin_y = 0.15 * height / cam.fy;
  const double lo_x = -cam.cx / cam.fx - margin_x, hi_x = (width - cam.cx) / cam.fx + margin_x;
  const double lo_y = -cam.cy / cam.fy - margin_y, hi_y = (height - cam.cy) / cam.fy + margin_y;
  out.tx_inside = out.x_over_z >= lo_x && out.x_over_z <= hi_x;
  out.ty_inside = out.y_over_z >= lo_y && out.y_over_z <= hi_y;
  out.tx = std::min(std::max(out.x_over_z, lo_x), hi_x);
  out.ty = std::min(std::max(out.y_over_z, lo_y), hi_y);
  const double jx = cam.fx / out.z, jy = cam.fy / out.z;
  for (int k = 0; k < 3; ++k) {
    out.row_x[k] = jx * (out.axes[k] - out.tx * out.axes[6 + k]);
    out.row_y[k] = jy * (out.axes[3 + k] - out.ty * out.axes[6 + k]);
  }
  out.sxx = out.row_x[0] * out.row_x[0] + out.row_x[1] * out.row_x[1] + out.row_x[2] * out.row_x[2] + eps2d;
  out.syy = out.row_y[0] * out.row_y[0] + out.row_y[1] * out.row_y[1] + out.row_y[2] * out.row_y[2] + eps2d;
  out.sxy = out.row_x[0] * out.row_y[0] + out.row_x[1] * out.row_y[1] + out.row_x[2] * out.row_y[2];
  out.det = out.sxx * out.syy - out.sxy * out.sxy;
}

void check_projection_inputs(const at::Tensor& means, const at::Tensor& quats, const at::Tensor& scales,
                             const at::Tensor& viewmats, const at::Tensor& intrinsics) {
  TORCH_CHECK(means.dim() == 3 && means.size(2) == 3, "means must be [B, N, 3], got ", means.sizes());
  const auto b = means.size(0), n = means.size(1);
  TORCH_CHECK(quats.sizes() == at::IntArrayRef({b, n, 4}), "quats must be [B, N, 4], got ", quats.sizes());
  TORCH_CHECK(scales.sizes() == at::IntArrayRef({b, n, 3}), "scales must be [B, N, 3], got ", scales.sizes());
  TORCH_CHECK(viewmats.dim() == 4 && viewmats.size(0) == b && viewmats.size(2) == 3 && viewmats.size(3) == 4,
              "viewmats must be [B, V, 3, 4], got ", viewmats.sizes());
  TORCH_CHECK(intrinsics.sizes() == at::IntArrayRef({b, viewmats.size(1), 3, 3}), "intrinsics must be [B, V, 3, 3], got ",
              intrinsics.sizes());
  for (const auto* t : {&means, &quats, &scales, &viewmats, &intrinsics}) {
    TORCH_CHECK(t->device().is_cpu(), "the CPU projection runs on the CPU");
    TORCH_CHECK(t->scalar_type() == means.scalar_type(), "all inputs must share one dtype");
  }
}

// Returns means2d [B, V, N, 2], conics [B, V, N, 3], depth [B, V, N].
std::vector<at::Tensor> project_forward(const at::Tensor& means_in, const at::Tensor& quats_in, const at::Tensor& scales_in,
                                        const at::Tensor& viewmats_in, const at::Tensor& intrinsics_in, int64_t width,
                                        int64_t height, double near_plane, double eps2d) {
  check_projection_inputs(means_in, quats_in, scales_in, viewmats_in, intrinsics_in);
  const auto means = means_in.contiguous(), quats = quats_in.contiguous(), scales = scales_in.contiguous();
  const auto viewmats = viewmats_in.contiguous(), intrinsics = intrinsics_in.contiguous();
  const int64_t batch = means.size(0), n = means.size(1), views = viewmats.size(1);
  auto means2d = at::empty({batch, views, n, 2}, means.options());
  auto conics = at::empty({batch, views, n, 3}, means.options());
  auto depth = at::empty({batch, views, n}, means.options());
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    const scalar_t *means_data = means.data_ptr<scalar_t>(), *quats_data = quats.data_ptr<scalar_t>();
    const scalar_t *scales_data = scales.data_ptr<scalar_t>(), *viewmats_data = viewmats.data_ptr<scalar_t>();
    const scalar_t* intrinsics_data = intrinsics.data_ptr<scalar_t>();
    scalar_t *means2d_data = means2d.data_ptr<scalar_t>(), *conics_data = conics.data_ptr<scalar_t>();
    scalar_t* depth_data = depth.data_ptr<scalar_t>();
    at::parallel_for(0, batch, 1, [&](int64_t first, int64_t last) {
      Projected proj;
      std::vector<double> rotations(9 * n);
      for (int64_t b = first; b < last; ++b) {
        for (int64_t i = 0; i < n; ++i) {
          double q[4];
          for (int k = 0; k < 4; ++k) q[k] = quats_data[4 * (b * n + i) + k];
          const double norm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12);
          quat_rotation(q, norm, &rotations[9 * i]);
        }
        for (int64_t v = 0; v < views; ++v) {
          const int64_t view = b * views + v;
          const Camera cam = camera_of(viewmats_data + view * 12, intrinsics_data + view * 9);
          for (int64_t i = 0; i < n; ++i) {
            const int64_t g = b * n + i;
            double mean[3], scale[3];
            for (int k = 0; k < 3; ++k) mean[k] = means_data[3 * g + k], scale[k] = scales_data[3 * g + k];
            project_one(cam, mean, &rotations[9 * i], scale, width, height, near_plane, eps2d, proj);
            const int64_t out = view * n + i;
            scalar_t* m2 = means2d_data + 2 * out;
            m2[0] = cam.fx * proj.x_over_z + cam.cx, m2[1] = cam.fy * proj.y_over_z + cam.cy;
            scalar_t* conic = conics_data + 3 * out;
            const double inv_det = 1.0 / proj.det;
            conic[0] = proj.syy * inv_det, conic[1] = -proj.sxy * inv_det, conic[2] = proj.sxx * inv_det;
            depth_data[out] = proj.cam[2];
          }
        }
      }
    });
  });
  return {means2d, conics, depth};
}

// Gradients of means [B, N, 3], quats [B, N, 4] and scales [B, N, 3], summed over views.
std::vector<at::Tensor> project_backward(const at::Tensor& grad_means2d_in, const at::Tensor& grad_conics_in,
                                         const at::Tensor& grad_depth_in, const at::Tensor& means_in,
                                         const at::Tensor& quats_in, const at::Tensor& scales_in,
                                         const at::Tensor& viewmats_in, const at::Tensor& intrinsics_in, int64_t width,
                                         int64_t height, double near_plane, double eps2d) {
  check_projection_inputs(means_in, quats_in, scales_in, viewmats_in, intrinsics_in);
  const auto means = means_in.contiguous(), quats = quats_in.contiguous(), scales = scales_in.contiguous();
  const auto viewmats = viewmats_in.contiguous(), intrinsics = intrinsics_in.contiguous();
  const auto grad_means2d = grad_means2d_in.contiguous(), grad_conics = grad_conics_in.contiguous();
  const auto grad_depth = grad_depth_in.contiguous();
  const int64_t batch = means.size(0), n = means.size(1), views = viewmats.size(1);
  TORCH_CHECK(grad_means2d.sizes() == at::IntArrayRef({batch, views, n, 2}) &&
                  grad_conics.sizes() == at::IntArrayRef({batch, views, n, 3}) &&
                  grad_depth.sizes() == at::IntArrayRef({batch, views, n}),
              "the projection's gradients must be [B, V, N, 2], [B, V, N, 3] and [B, V, N]");
  auto grad_means = at::empty_like(means), grad_quats = at::empty_like(quats), grad_scales = at::empty_like(scales);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
    const scalar_t *means_data = means.data_ptr<scalar_t>(), *quats_data = quats.data_ptr<scalar_t>();
    const scalar_t *scales_data = scales.data_ptr<scalar_t>(), *viewmats_data = viewmats.data_ptr<scalar_t>();
    const scalar_t* intrinsics_data = intrinsics.data_ptr<scalar_t>();
    const scalar_t *grad_means2d_data = grad_means2d.data_ptr<scalar_t>(), *grad_conics_data = grad_conics.data_ptr<scalar_t>();
    const scalar_t* grad_depth_data = grad_depth.data_ptr<scalar_t>();
    scalar_t *grad_means_data = grad_means.data_ptr<scalar_t>(), *grad_quats_data = grad_quats.data_ptr<scalar_t>();
    scalar_t* grad_scales_data = grad_scales.data_ptr<scalar_t>();
    at::parallel_for(0, batch, 1, [&](int64_t first, int64_t last) {
      Projected proj;
      std::vector<Camera> cams(views);
      for (int64_t b = first; b < last; ++b) {
        for (int64_t v = 0; v < views; ++v)
          cams[v] = camera_of(viewmats_data + (b * views + v) * 12, intrinsics_data + (b * views + v) * 9);
        for (int64_t i = 0; i < n; ++i) {
          const int64_t g = b * n + i;
          double mean[3], q[4], scale[3], rot_q[9];
          for (int k = 0; k < 3; ++k) mean[k] = means_data[3 * g + k], scale[k] = scales_data[3 * g + k];
          for (int k = 0; k < 4; ++k) q[k] = quats_data[4 * g + k];
          const double norm = std::max(std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12);
          quat_rotation(q, norm, rot_q);
          double g_mean[3] = {0, 0, 0}, g_scale[3] = {0, 0, 0}, g_rot[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
          for (int64_t v = 0; v < views; ++v) {
            const Camera& cam = cams[v];
            project_one(cam, mean, rot_q, scale, width, height, near_plane, eps2d, proj);
            const int64_t out = (b * views + v) * n + i;
            const scalar_t* gm = grad_means2d_data + 2 * out;
            const scalar_t* gc = grad_conics_data + 3 * out;
            // conic = (syy, -sxy, sxx) / det, det = sxx syy - sxy^2
            const double inv_det = 1.0 / proj.det;
            const double k = (-double(gc[0]) * proj.syy + double(gc[1]) * proj.sxy - double(gc[2]) * proj.sxx) * inv_det * inv_det;
            const double g_sxx = gc[2] * inv_det + k * proj.syy;
            const double g_syy = gc[0] * inv_det + k * proj.sxx;
            const double g_sxy = -gc[1] * inv_det - 2.0 * k * proj.sxy;
            const double jx = cam.fx / proj.z, jy = cam.fy / proj.z;
            double g_axes[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, g_tx = 0, g_ty = 0, g_z = 0;
            for (int c = 0; c < 3; ++c) {
              const double g_row_x = 2.0 * g_sxx * proj.row_x[c] + g_sxy * proj.row_y[c];
              const double g_row_y = 2.0 * g_syy * proj.row_y[c] + g_sxy * proj.row_x[c];
              g_axes[c] += g_row_x * jx;
              g_axes[3 + c] += g_row_y * jy;
              g_axes[6 + c] -= g_row_x * jx * proj.tx + g_row_y * jy * proj.ty;
              g_tx -= g_row_x * jx * proj.axes[6 + c];
              g_ty -= g_row_y * jy * proj.axes[6 + c];
              g_z -= (g_row_x * proj.row_x[c] + g_row_y * proj.row_y[c]) / proj.z;
            }
            const double g_x_over_z = gm[0] * cam.fx + (proj.tx_inside ? g_tx : 0.0);
            const double g_y_over_z = gm[1] * cam.fy + (proj.ty_inside ? g_ty : 0.0);
            double g_cam[3];
            g_cam[0] = g_x_over_z / proj.z;
            g_cam[1] = g_y_over_z / proj.z;
            g_z -= (g_x_over_z * proj.cam[0] + g_y_over_z * proj.cam[1]) / (proj.z * proj.z);
            g_cam[2] = grad_depth_data[out] + (proj.z_above_near ? g_z : 0.0);
            // p = R mean + t; axes = R Rq S
            const double* r = cam.rotation;
            for (int j = 0; j < 3; ++j) {
              g_mean[j] += r[j] * g_cam[0] + r[3 + j] * g_cam[1] + r[6 + j] * g_cam[2];
              for (int c = 0; c < 3; ++c) {
                const double g_scaled = r[j] * g_axes[c] + r[3 + j] * g_axes[3 + c] + r[6 + j] * g_axes[6 + c];
                g_scale[c] += g_scaled * rot_q[3 * j + c];
                g_rot[3 * j + c] += g_scaled * scale[c];
              }
            }
          }
          // Rq of the normalised quaternion, then the normalisation.
          const double w = q[0] / norm, x = q[1] / norm, y = q[2] / norm, z = q[3] / norm;
          const double* G = g_rot;
          double g_unit[4];
          g_unit[0] = 2 * (-z * G[1] + y * G[2] + z * G[3] - x * G[5] - y * G[6] + x * G[7]);
          g_unit[1] = 2 * (y * G[1] + z * G[2] + y * G[3] - 2 * x * G[4] - w * G[5] + z * G[6] + w * G[7] - 2 * x * G[8]);
          g_unit[2] = 2 * (-2 * y * G[0] + x * G[1] + w * G[2] + x * G[3] + z * G[5] - w * G[6] + z * G[7] - 2 * y * G[8]);
          g_unit[3] = 2 * (-2 * z * G[0] - w * G[1] + x * G[2] + w * G[3] - 2 * z * G[4] + y * G[5] + x * G[6] + y * G[7]);
          const double unit[4] = {w, x, y, z};
          const double along = unit[0] * g_unit[0] + unit[1] * g_unit[1] + unit[2] * g_unit[2] + unit[3] * g_unit[3];
          const bool normalised = norm > 1e-12;  // below F.normalize's eps the quaternion is only divided by 1e-12
          scalar_t* gq = grad_quats_data + 4 * g;
          for (int c = 0; c < 4; ++c) gq[c] = (g_unit[c] - (normalised ? unit[c] * along : 0.0)) / norm;
          for (int c = 0; c < 3; ++c) {
            grad_means_data[3 * g + c] = g_mean[c];
            grad_scales_data[3 * g + c] = g_scale[c];
          }
        }
      }
    });
  });
  return {grad_means, grad_quats, grad_scales};
}

// ---------------------------------------------------------------------------
// Compositing

void check_composite_inputs(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& log_opacity,
                            const at::Tensor& depth, const at::Tensor& features) {
  TORCH_CHECK(means2d.dim() == 4 && means2d.size(3) == 2, "means2d must be [B, V, N, 2], got ", means2d.sizes());
  const auto b = means2d.size(0), v = means2d.size(1), n = means2d.size(2);
  TORCH_CHECK(conics.sizes() == at::IntArrayRef({b, v, n, 3}), "conics must be [B, V, N, 3], got ", conics.sizes());
  TORCH_CHECK(depth.sizes() == at::IntArrayRef({b, v, n}), "depth must be [B, V, N], got ", depth.sizes());
  TORCH_CHECK(log_opacity.sizes() == at::IntArrayRef({b, n}), "log_opacity must be [B, N], got ", log_opacity.sizes());
  TORCH_CHECK(features.dim() == 3 && features.size(0) == b && features.size(1) == n, "features must be [B, N, C], got ",
              features.sizes());
  for (const auto* t : {&means2d, &conics, &log_opacity, &depth, &features}) {
    TORCH_CHECK(t->device().is_cpu(), "the sparse compositor runs on the CPU");
    TORCH_CHECK(t->scalar_type() == means2d.scalar_type(), "all inputs must share one dtype");
  }
}

template <typename scalar_t>
View<scalar_t> view_of(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& log_opacity,
                       const at::Tensor& depth, int64_t b, int64_t v, const std::vector<int64_t>* order) {
  const int64_t n = means2d.size(2), view = b * means2d.size(1) + v;
  return {means2d.data_ptr<scalar_t>() + view * n * 2, conics.data_ptr<scalar_t>() + view * n * 3,
          log_opacity.data_ptr<scalar_t>() + b * n, depth.data_ptr<scalar_t>() + view * n,
          order == nullptr ? nullptr : order->data(), order == nullptr ? 0 : static_cast<int64_t>(order->size())};
}

// The visible Gaussians of one view front to back: by depth, ties by index (as a stable
// argsort of the depths, the dense path's order).
template <typename scalar_t>
void front_to_back(const scalar_t* depth, const bool* visible, int64_t n, std::vector<int64_t>& order) {
  order.clear();
  for (int64_t i = 0; i < n; ++i)
    if (visible[i]) order.push_back(i);
  std::sort(order.begin(), order.end(), [depth](int64_t a, int64_t b) {
    return depth[a] < depth[b] || (!(depth[b] < depth[a]) && a < b);
  });
}

// Returns out [B, V, P, C + 2] (the sums, or with normalise the features and depth divided by
// max(coverage, 1e-12), and the coverage) and the pixel lists, for the backward: offsets [B, V, P + 1]
// int32 (within the view's entries), first [B, V] int64 (where the view's entries start)
// and entries [sum of list lengths] int32.
std::vector<at::Tensor> composite_forward(const at::Tensor& means2d_in, const at::Tensor& conics_in,
                                          const at::Tensor& log_opacity_in, const at::Tensor& depth_in,
                                          const at::Tensor& features_in, const at::Tensor& visible_in, int64_t width,
                                          int64_t height, double log_alpha_cut, bool normalise) {
  check_composite_inputs(means2d_in, conics_in, log_opacity_in, depth_in, features_in);
  TORCH_CHECK(visible_in.sizes() == depth_in.sizes() && visible_in.scalar_type() == at::kBool,
              "visible must be bool [B, V, N], got ", visible_in.scalar_type(), " ", visible_in.sizes());
  const auto means2d = means2d_in.contiguous(), conics = conics_in.contiguous(), log_opacity = log_opacity_in.contiguous();
  const auto depth = depth_in.contiguous(), features = features_in.contiguous(), visible = visible_in.contiguous();
  const int64_t batch = means2d.size(0), views = means2d.size(1), n = means2d.size(2), channels = features.size(2);
  const int64_t pixels = width * height, stride = channels + 2;
  auto out = at::empty({batch, views, pixels, stride}, means2d.options());
  auto offsets = at::empty({batch, views, pixels + 1}, at::kInt);
  std::vector<std::vector<int32_t>> entries(batch * views);
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "composite_forward", [&] {
    at::parallel_for(0, batch, 1, [&](int64_t first, int64_t last) {
      PixelLists lists;
      PixelScratch<scalar_t> scratch;
      scratch.reserve(n, stride);
      std::vector<int64_t> order;
      for (int64_t b = first; b < last; ++b) {
        const scalar_t* feats = features.data_ptr<scalar_t>() + b * n * channels;
        for (int64_t v = 0; v < views; ++v) {
          const int64_t index = b * views + v;
          front_to_back(depth.data_ptr<scalar_t>() + index * n, visible.data_ptr<bool>() + index * n, n, order);
          const auto view = view_of<scalar_t>(means2d, conics, log_opacity, depth, b, v, &order);
          scalar_t* view_out = out.data_ptr<scalar_t>() + index * pixels * stride;
          build_lists(view, width, height, log_alpha_cut, lists);
          if (channels == 64)
            composite_view<scalar_t, 64>(view, feats, channels, width, height, log_alpha_cut, normalise, lists, scratch,
                                         view_out);
          else
            composite_view<scalar_t, kAnyChannels>(view, feats, channels, width, height, log_alpha_cut, normalise, lists,
                                                   scratch, view_out);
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

// Gradients of means2d, conics, log_opacity (summed over views), depth and features (or an empty tensor).
std::vector<at::Tensor> composite_backward(const at::Tensor& grad_out_in, const at::Tensor& out_in,
                                           const at::Tensor& offsets, const at::Tensor& first_entry,
                                           const at::Tensor& entries, const at::Tensor& means2d_in,
                                           const at::Tensor& conics_in, const at::Tensor& log_opacity_in,
                                           const at::Tensor& depth_in, const at::Tensor& features_in, int64_t width,
                                           int64_t height, double log_alpha_cut, bool normalised, bool features_grad) {
  check_composite_inputs(means2d_in, conics_in, log_opacity_in, depth_in, features_in);
  const auto means2d = means2d_in.contiguous(), conics = conics_in.contiguous(), log_opacity = log_opacity_in.contiguous();
  const auto depth = depth_in.contiguous(), features = features_in.contiguous();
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
      scratch.reserve(n, stride);
      std::vector<double> grads, grad_lo;
      for (int64_t b = first; b < last; ++b) {
        const scalar_t* feats = features.data_ptr<scalar_t>() + b * n * channels;
        scalar_t* grad_feats = features_grad ? grad_features.data_ptr<scalar_t>() + b * n * channels : nullptr;
        grad_lo.assign(n, 0.0);
        for (int64_t v = 0; v < views; ++v) {
          const int64_t index = b * views + v;
          const auto view = view_of<scalar_t>(means2d, conics, log_opacity, depth, b, v, nullptr);
          const scalar_t* view_out = out.data_ptr<scalar_t>() + index * pixels * stride;
          const scalar_t* view_grad = grad_out.data_ptr<scalar_t>() + index * pixels * stride;
          const int32_t* view_offsets = offsets.data_ptr<int32_t>() + index * (pixels + 1);
          const int32_t* view_entries = entries.data_ptr<int32_t>() + first_entry.data_ptr<int64_t>()[index];
          grads.assign(7 * n, 0.0);
          if (channels == 64)
            composite_view_backward<scalar_t, 64>(view, feats, channels, width, height, log_alpha_cut, normalised, view_grad,
                                                  view_out, view_offsets, view_entries, scratch, grads.data(), grad_feats);
          else
            composite_view_backward<scalar_t, kAnyChannels>(view, feats, channels, width, height, log_alpha_cut, normalised,
                                                            view_grad, view_out, view_offsets, view_entries, scratch,
                                                            grads.data(), grad_feats);
          scalar_t* gm = grad_means2d.data_ptr<scalar_t>() + index * n * 2;
          scalar_t* gc = grad_conics.data_ptr<scalar_t>() + index * n * 3;
          scalar_t* gz = grad_depth.data_ptr<scalar_t>() + index * n;
          for (int64_t i = 0; i < n; ++i) {
            const double* gi = &grads[7 * i];
            gm[2 * i] = gi[0], gm[2 * i + 1] = gi[1];
            gc[3 * i] = gi[2], gc[3 * i + 1] = gi[3], gc[3 * i + 2] = gi[4];
            grad_lo[i] += gi[5], gz[i] = gi[6];
          }
        }
        scalar_t* glo = grad_log_opacity.data_ptr<scalar_t>() + b * n;
        for (int64_t i = 0; i < n; ++i) glo[i] = grad_lo[i];
      }
    });
  });
  return {grad_means2d, grad_conics, grad_log_opacity, grad_depth, grad_features};
}

}  // namespace

TORCH_LIBRARY(gaussianwam_splat, m) {
  m.def("project_forward(Tensor means, Tensor quats, Tensor scales, Tensor viewmats, Tensor intrinsics, int width, "
        "int height, float near_plane, float eps2d) -> Tensor[]");
  m.def("project_backward(Tensor grad_means2d, Tensor grad_conics, Tensor grad_depth, Tensor means, Tensor quats, "
        "Tensor scales, Tensor viewmats, Tensor intrinsics, int width, int height, float near_plane, float eps2d) "
        "-> Tensor[]");
  m.def("composite_forward(Tensor means2d, Tensor conics, Tensor log_opacity, Tensor depth, Tensor features, "
        "Tensor visible, int width, int height, float log_alpha_cut, bool normalise) -> Tensor[]");
  m.def("composite_backward(Tensor grad_out, Tensor out, Tensor offsets, Tensor first_entry, Tensor entries, "
        "Tensor means2d, Tensor conics, Tensor log_opacity, Tensor depth, Tensor features, int width, int height, "
        "float log_alpha_cut, bool normalised, bool features_grad) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(gaussianwam_splat, CPU, m) {
  m.impl("project_forward", project_forward);
  m.impl("project_backward", project_backward);
  m.impl("composite_forward", composite_forward);
  m.impl("composite_backward", composite_backward);
}
