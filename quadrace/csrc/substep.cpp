// The world's physics substep for B drones in one loop: rate loop -> ESC speed -> motor lag -> rotor / aero
// wrench -> world frame -> MuJoCo's xfrc_applied (quadrace/substep.py has the same step in numpy, and the
// equations' documentation; this file must compute what that does, term for term).
//
// Built at install time as the Python extension quadrace._substep (setup.py, pybind11). Built with
// -ffp-contract=off: no fused multiply-adds, so every product and sum rounds as numpy's does.
//
// Arrays (float64, C-contiguous, held by the Kernel for its lifetime, all written or read in place):
//   qvel (B, 6) and xmat (B, 9), xfrc (B, 6): MuJoCo's views (velocities, body rotations, applied wrench);
//   W, VI, WC (4, B): rotor speeds (state), induced velocities (state), speed command (input when the rate loop
//   is not ours); CMD (S, 4, B): the commands of the control step's substeps; FB (3, B): body force out;
//   P (25, B) per-drone parameters and C (40,) constants, rows as laid out by quadrace/substep.py
//   (Substeps.NATIVE_ROWS).

#include <algorithm>
#include <cmath>
#include <string>

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

namespace py = pybind11;
using Arr = py::array_t<double, py::array::c_style>;

namespace {

enum Flags { FUSE_LOOP = 1, INFLOW = 2, DRAG_LIN = 4, DRAG_QUAD = 8, H_FORCE = 16, BLEND = 32, WARM = 64 };
enum Rows { DECAY, MEAN, K, OMAX, B0, C1, VH, SCALE, DL, DQ = DL + 3, HF = DQ + 3, KAPPA, J, JK = J + 3, MASS = JK + 3,
            LO, HI, NROWS };
enum Consts { K_NOM, RADIUS, TWO_RHO_A, MU_MAX, RX, RY = RX + 4, ARMS = RY + 4, ALLOC = ARMS + 12, NCONSTS = ALLOC + 16 };

double* data(Arr& a, const char* name, std::initializer_list<py::ssize_t> shape) {
  if (a.ndim() != (py::ssize_t)shape.size()) throw py::value_error(std::string(name) + ": wrong number of dimensions");
  int i = 0;
  for (auto n : shape)
    if (a.shape(i++) != n) throw py::value_error(std::string(name) + ": wrong shape");
  return a.mutable_data();
}

struct Kernel {
  Arr qvel_, xmat_, xfrc_, W_, VI_, WC_, CMD_, FB_, P_, C_;
  py::ssize_t B, S;
  double *qvel, *xmat, *xfrc, *W, *VI, *WC, *CMD, *FB, *P, *C;

  Kernel(Arr qv, Arr xm, Arr xf, Arr w, Arr vi, Arr wc, Arr cmd, Arr fb, Arr p, Arr c)
      : qvel_(qv), xmat_(xm), xfrc_(xf), W_(w), VI_(vi), WC_(wc), CMD_(cmd), FB_(fb), P_(p), C_(c) {
    B = qv.shape(0);
    S = cmd.ndim() == 3 ? cmd.shape(0) : 0;
    qvel = data(qvel_, "qvel", {B, 6});
    xmat = data(xmat_, "xmat", {B, 9});
    xfrc = data(xfrc_, "xfrc", {B, 6});
    W = data(W_, "W", {4, B});
    VI = data(VI_, "VI", {4, B});
    WC = data(WC_, "WC", {4, B});
    CMD = data(CMD_, "CMD", {S, 4, B});
    FB = data(FB_, "FB", {3, B});
    P = data(P_, "P", {NROWS, B});
    C = data(C_, "C", {NCONSTS});
  }

  void step(int s, int flags) {
    if (s < 0 || s >= S) throw py::index_error("substep out of range");
    const double* cmd = CMD + s * 4 * B;
    auto p = [&](int row, py::ssize_t b) { return P[row * B + b]; };
    const double k_nom = C[K_NOM], radius = C[RADIUS], tra = C[TWO_RHO_A], mu_max = C[MU_MAX];
    const double* rx = C + RX;
    const double* ry = C + RY;
    const double* arms = C + ARMS;  // (3, 4): rotor thrusts -> roll, pitch, yaw / kappa
    const double* A = C + ALLOC;    // (4, 4): rotor thrusts = A [m c, tau]
    const int iters = (flags & WARM) ? 1 : 4;
    for (py::ssize_t b = 0; b < B; ++b) {
      const double* v = qvel + 6 * b;
      const double* w = v + 3;
      const double* R = xmat + 9 * b;
      double wcmd[4];
      if (flags & FUSE_LOOP) {  // RateController.rotor_thrusts + RotorAero.speed_for_thrust
        double Jw[3], wr[4];
        for (int i = 0; i < 3; ++i) Jw[i] = p(J + i, b) * w[i];
        const double cr[3] = {w[1] * Jw[2] - w[2] * Jw[1], w[2] * Jw[0] - w[0] * Jw[2], w[0] * Jw[1] - w[1] * Jw[0]};
        wr[0] = p(MASS, b) * cmd[b];
        for (int i = 0; i < 3; ++i) wr[1 + i] = p(JK + i, b) * (cmd[(1 + i) * B + b] - w[i]) + cr[i];
        for (int j = 0; j < 4; ++j) {
          double f = A[4 * j] * wr[0];
          for (int i = 1; i < 4; ++i) f += A[4 * j + i] * wr[i];
          f = std::min(std::max(f, p(LO, b)), p(HI, b));
          wcmd[j] = std::min(std::sqrt(f / k_nom), p(OMAX, b));
        }
      } else {
        for (int j = 0; j < 4; ++j) wcmd[j] = WC[j * B + b];
      }
      double M[4], T[4];
      for (int j = 0; j < 4; ++j) {  // exact first-order lag: end speed and step-averaged speed
        const double gap = W[j * B + b] - wcmd[j];
        W[j * B + b] = gap * p(DECAY, b) + wcmd[j];
        M[j] = gap * p(MEAN, b) + wcmd[j];
      }
      double vb[3];
      for (int j = 0; j < 3; ++j) vb[j] = (R[j] * v[0] + R[3 + j] * v[1]) + R[6 + j] * v[2];  // R^T v
      const double k = p(K, b);
      if (flags & INFLOW) {  // RotorInflow.thrust, warm-started from VI
        const double b0 = p(B0, b), c1 = p(C1, b), vh = p(VH, b);
        for (int j = 0; j < 4; ++j) {
          const double hx = ry[j] * -w[2] + vb[0], hy = rx[j] * w[2] + vb[1];
          const double hz = (ry[j] * w[0] + vb[2]) + (-rx[j]) * w[1];
          const double ve = std::sqrt(hx * hx + hy * hy);
          double mu2 = std::min(ve / (M[j] * radius + 1e-9), mu_max);
          mu2 = mu2 * mu2;
          const double blade = ((M[j] * M[j]) * b0) * (mu2 * 1.5 + 1.0);
          const double c1w = c1 * M[j], vhw = vh * M[j];
          double vi = (flags & WARM) ? VI[j * B + b] : vhw;
          const double ve2 = ve * ve + 1e-12, ub = vhw * 4.0 + 1e-6, nc = -c1w, ldg = nc - 1e-9;
          for (int it = 0; it < iters; ++it) {
            const double u = vi + hz;
            const double sq = std::sqrt(u * u + ve2);
            const double g = (blade - c1w * u) - (vi * tra) * sq;
            const double dg = std::min(nc - (((vi * u) / sq + sq) * tra), ldg);
            vi = std::min(std::max(vi - g / dg, 0.0), ub);
          }
          VI[j * B + b] = vi;
          double t = std::max(blade - (vi + hz) * c1w, 0.0);
          if (flags & BLEND) {
            const double st = (M[j] * M[j]) * k;
            t = (t - st) * p(SCALE, b) + st;
          }
          T[j] = t;
        }
      } else {
        for (int j = 0; j < 4; ++j) T[j] = (M[j] * M[j]) * k;
      }
      double fb[3] = {0.0, 0.0, ((T[0] + T[1]) + T[2]) + T[3]};
      if (flags & DRAG_LIN)
        for (int i = 0; i < 3; ++i) fb[i] = fb[i] - p(DL + i, b) * vb[i];
      if (flags & DRAG_QUAD)
        for (int i = 0; i < 3; ++i) fb[i] -= (std::abs(vb[i]) * p(DQ + i, b)) * vb[i];
      if (flags & H_FORCE) {
        const double h = (((M[0] + M[1]) + M[2]) + M[3]) * p(HF, b);
        for (int i = 0; i < 2; ++i) fb[i] -= vb[i] * h;
      }
      double tb[3];
      for (int r = 0; r < 3; ++r) {
        double t = arms[4 * r] * T[0];
        for (int j = 1; j < 4; ++j) t += arms[4 * r + j] * T[j];
        tb[r] = t;
      }
      tb[2] *= p(KAPPA, b);
      double* out = xfrc + 6 * b;
      for (int i = 0; i < 3; ++i) {  // R @ force, R @ torque
        out[i] = (R[3 * i] * fb[0] + R[3 * i + 1] * fb[1]) + R[3 * i + 2] * fb[2];
        out[3 + i] = (R[3 * i] * tb[0] + R[3 * i + 1] * tb[1]) + R[3 * i + 2] * tb[2];
        FB[i * B + b] = fb[i];
      }
    }
  }
};

}  // namespace

PYBIND11_MODULE(_substep, m) {
  using namespace pybind11::literals;
  m.doc() = "quadrace's physics substep for B drones (C++; quadrace/substep.py is the same step in numpy)";
  m.attr("ABI_VERSION") = 1;
  m.attr("SOURCE_SHA") = QUADRACE_SOURCE_SHA;  // sha256 of this file at build time (stale-build check)
  m.attr("NROWS") = (int)NROWS;
  m.attr("NCONSTS") = (int)NCONSTS;
  py::class_<Kernel>(m, "Kernel")
      .def(py::init<Arr, Arr, Arr, Arr, Arr, Arr, Arr, Arr, Arr, Arr>(), "qvel"_a.noconvert(), "xmat"_a.noconvert(),
           "xfrc"_a.noconvert(), "W"_a.noconvert(), "VI"_a.noconvert(), "WC"_a.noconvert(), "CMD"_a.noconvert(),
           "FB"_a.noconvert(), "P"_a.noconvert(), "C"_a.noconvert(),
           "holds the arrays (no copies: each must be float64, C-contiguous, of its shape)")
      .def("step", &Kernel::step, "s"_a, "flags"_a, "one substep s of the control step, in place");
}
