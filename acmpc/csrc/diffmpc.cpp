// Batched box-constrained iLQR and its implicit-differentiation backward for the quadrotor MPC models.
//
// Built at install time as the Python extension acmpc._diffmpc (setup.py, pybind11; no torch headers).
// All arithmetic is float64; tensors come in as float32 or float64 (template IO). One problem at a time
// (small fixed-size matrices stay in cache); the batch loop is the outer loop.
//
// Problem (mpc.pytorch convention, time-major arrays (N, B, ...)):
//   min_u  sum_{t=0}^{N-1} 0.5 tau_t' C_t tau_t + c_t' tau_t,   tau_t = [x_t; u_t]   (nt = nx + nu)
//   s.t.   x_0 = x_init,  x_{t+1} = f(x_t, u_t) for t = 0..N-2,  lo <= u_t <= hi.
//
// Parameter block (double[36]): 0 mass, 1 g, 2..4 inertia diag, 5..20 allocation (4x4 row-major, rows
// [T, tau_x, tau_y, tau_z]), 21 dt, 22 integrator (1 rk4, 0 euler), 23..26 u_lower, 27..30 u_upper, 31..33 the
// body-rate loop's gains K (1/s; ctbr_loop, ctbr_lag), 34 the motor time constant tm (s; ctbr_lag), 35 unused.
// Settings block (double[16]): see acmpc/solver.py MPCSettings.native().

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <optional>
#include <string>
#include <vector>

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

namespace py = pybind11;

#ifdef ACMPC_PROFILE  // profiling builds: keep the hot functions visible to perf
#define HOT __attribute__((noinline))
#else
#define HOT
#endif

namespace {

struct Params {
  double m, g, J[3], A[4][4], dt;
  int rk4;
  double lo[4], hi[4], K[3], tm;
  explicit Params(const double* p) {
    m = p[0]; g = p[1];
    for (int i = 0; i < 3; ++i) J[i] = p[2 + i];
    for (int i = 0; i < 16; ++i) A[i / 4][i % 4] = p[5 + i];
    dt = p[21]; rk4 = p[22] > 0.5;
    for (int i = 0; i < 4; ++i) { lo[i] = p[23 + i]; hi[i] = p[27 + i]; }
    for (int i = 0; i < 3; ++i) K[i] = p[31 + i];
    tm = p[34];
  }
};

struct Settings {
  int max_iter, ls_max, qp_max;
  double tol, step_tol, ls_decay, reg_init, reg_max, reg_factor, u_tol;
  explicit Settings(const double* s) {
    max_iter = (int)s[0]; tol = s[1]; step_tol = s[2]; ls_decay = s[3]; ls_max = (int)s[4];
    reg_init = s[5]; reg_max = s[6]; reg_factor = s[7]; qp_max = (int)s[8]; u_tol = s[9];
  }
};

// ---------------------------------------------------------------------------------------- shared pieces
// r = R(q) e3 and its Jacobian dr/dq (3x4)
inline void re3(const double* q, double* r) {
  r[0] = 2 * (q[0] * q[2] + q[1] * q[3]);
  r[1] = 2 * (q[2] * q[3] - q[0] * q[1]);
  r[2] = q[0] * q[0] - q[1] * q[1] - q[2] * q[2] + q[3] * q[3];
}
inline void qdot(const double* q, const double* w, double* o) {
  o[0] = 0.5 * (-q[1] * w[0] - q[2] * w[1] - q[3] * w[2]);
  o[1] = 0.5 * (q[0] * w[0] + q[2] * w[2] - q[3] * w[1]);
  o[2] = 0.5 * (q[0] * w[1] - q[1] * w[2] + q[3] * w[0]);
  o[3] = 0.5 * (q[0] * w[2] + q[1] * w[1] - q[2] * w[0]);
}
// d q'/dq = 0.5 Omega(w) into M (row stride ld) at (r0, c0); d q'/dw = 0.5 Xi(q) at (r0, cw)
inline void fill_qdot_jac(const double* q, const double* w, double* M, int ld, int r0, int c0, int cw) {
  const double Om[4][4] = {{0, -w[0], -w[1], -w[2]}, {w[0], 0, w[2], -w[1]},
                           {w[1], -w[2], 0, w[0]}, {w[2], w[1], -w[0], 0}};
  const double Xi[4][3] = {{-q[1], -q[2], -q[3]}, {q[0], -q[3], q[2]}, {q[3], q[0], -q[1]}, {-q[2], q[1], q[0]}};
  for (int i = 0; i < 4; ++i) {
    for (int j = 0; j < 4; ++j) M[(r0 + i) * ld + c0 + j] = 0.5 * Om[i][j];
    for (int j = 0; j < 3; ++j) M[(r0 + i) * ld + cw + j] = 0.5 * Xi[i][j];
  }
}
// d(T/m R e3)/dq = (2T/m) * dR3 at (r0, c0)
inline void fill_vdot_q(const double* q, double T, double m, double* M, int ld, int r0, int c0) {
  const double s = 2.0 * T / m;
  const double D[3][4] = {{q[2], q[3], q[0], q[1]}, {-q[1], -q[0], q[3], q[2]}, {q[0], -q[1], -q[2], q[3]}};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 4; ++j) M[(r0 + i) * ld + c0 + j] = s * D[i][j];
}
// curvature of mu_q' q'(q, w): symmetric cross block q (rows iq..) x w (cols iw..), added to H (NT x NT)
inline void hess_qdot(const double* mu, double* H, int ld, int iq, int iw) {
  const double c[3][4] = {{mu[1], -mu[0], -mu[3], mu[2]}, {mu[2], mu[3], -mu[0], -mu[1]},
                          {mu[3], -mu[2], mu[1], -mu[0]}};
  for (int k = 0; k < 3; ++k)
    for (int j = 0; j < 4; ++j) {
      H[(iw + k) * ld + iq + j] += 0.5 * c[k][j];
      H[(iq + j) * ld + iw + k] += 0.5 * c[k][j];
    }
}
// curvature of mu_v' (T/m) R(q) e3: qq block (T/m) d2s, q-T block (1/m) ds for thrust inputs it[0..nt)
inline void hess_vdot(const double* q, const double* mu, double T, double m, double* H, int ld, int iq,
                      const int* it, int nth) {
  const double d2[4][4] = {{mu[2], -mu[1], mu[0], 0}, {-mu[1], -mu[2], 0, mu[0]},
                           {mu[0], 0, -mu[2], mu[1]}, {0, mu[0], mu[1], mu[2]}};
  const double ds[4] = {mu[0] * q[2] - mu[1] * q[1] + mu[2] * q[0], mu[0] * q[3] - mu[1] * q[0] - mu[2] * q[1],
                        mu[0] * q[0] + mu[1] * q[3] - mu[2] * q[2], mu[0] * q[1] + mu[1] * q[2] + mu[2] * q[3]};
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) H[(iq + i) * ld + iq + j] += 2.0 * T / m * d2[i][j];
  for (int a = 0; a < nth; ++a)
    for (int j = 0; j < 4; ++j) {
      H[(iq + j) * ld + it[a]] += 2.0 / m * ds[j];
      H[it[a] * ld + iq + j] += 2.0 / m * ds[j];
    }
}

// ---------------------------------------------------------------------------------------- models

// structured products with the continuous Jacobian (no dense fill): rows of A_c are short combinations
inline void qdot_mats(const double* q, const double* w, double Om[4][4], double Xi[4][3]) {
  const double o[4][4] = {{0, -w[0], -w[1], -w[2]}, {w[0], 0, w[2], -w[1]}, {w[1], -w[2], 0, w[0]}, {w[2], w[1], -w[0], 0}};
  const double x[4][3] = {{-q[1], -q[2], -q[3]}, {q[0], -q[3], q[2]}, {q[3], q[0], -q[1]}, {-q[2], q[1], q[0]}};
  for (int i = 0; i < 4; ++i) {
    for (int j = 0; j < 4; ++j) Om[i][j] = 0.5 * o[i][j];
    for (int j = 0; j < 3; ++j) Xi[i][j] = 0.5 * x[i][j];
  }
}
inline void dre3(const double* q, double sc, double dR[3][4]) {
  const double D[3][4] = {{q[2], q[3], q[0], q[1]}, {-q[1], -q[0], q[3], q[2]}, {q[0], -q[1], -q[2], q[3]}};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 4; ++j) dR[i][j] = sc * D[i][j];
}
// rows p, q, v of A_c D for the models with omega as a state (rotor, ctbr_loop): p' = v, q' = Om q + Xi omega,
// v' = dR q (the thrust column is added by the model); D (NX x C) on the CI columns
template <int C>
inline void apply_pqv(const double Om[4][4], const double Xi[4][3], const double dR[3][4], const double* D,
                      double* out) {
  const double *Dq = D + 3 * C, *Dv = D + 7 * C, *Dw = D + 10 * C;
  for (int i = 0; i < 3; ++i)
    for (int b = 0; b < C; ++b) out[i * C + b] = Dv[i * C + b];
  for (int i = 0; i < 4; ++i)
    for (int b = 0; b < C; ++b)
      out[(3 + i) * C + b] = Om[i][0] * Dq[b] + Om[i][1] * Dq[C + b] + Om[i][2] * Dq[2 * C + b] +
                             Om[i][3] * Dq[3 * C + b] + Xi[i][0] * Dw[b] + Xi[i][1] * Dw[C + b] + Xi[i][2] * Dw[2 * C + b];
  for (int i = 0; i < 3; ++i)
    for (int b = 0; b < C; ++b)
      out[(7 + i) * C + b] = dR[i][0] * Dq[b] + dR[i][1] * Dq[C + b] + dR[i][2] * Dq[2 * C + b] + dR[i][3] * Dq[3 * C + b];
}
// entries p, v, q of A_c' mu shared by every model (omega's column is the model's)
inline void applyT_pqv(const double Om[4][4], const double dR[3][4], const double* mu, double* out) {
  for (int i = 0; i < 3; ++i) { out[i] = 0.0; out[7 + i] = mu[i]; }
  for (int j = 0; j < 4; ++j) {
    double s = 0.0;
    for (int i = 0; i < 4; ++i) s += Om[i][j] * mu[3 + i];
    for (int i = 0; i < 3; ++i) s += dR[i][j] * mu[7 + i];
    out[3 + j] = s;
  }
}
struct Rotor {
  static constexpr int NX = 13, NU = 4, NT = 17, NC = 11;
  static constexpr int CI[NC] = {3, 4, 5, 6, 10, 11, 12, 13, 14, 15, 16};  // coords with curvature
  static void f(const Params& P, const double* x, const double* u, double* o) {
    const double T = P.A[0][0] * u[0] + P.A[0][1] * u[1] + P.A[0][2] * u[2] + P.A[0][3] * u[3];
    double tau[3];
    for (int i = 0; i < 3; ++i)
      tau[i] = P.A[i + 1][0] * u[0] + P.A[i + 1][1] * u[1] + P.A[i + 1][2] * u[2] + P.A[i + 1][3] * u[3];
    const double* q = x + 3; const double* w = x + 10;
    o[0] = x[7]; o[1] = x[8]; o[2] = x[9];
    qdot(q, w, o + 3);
    double r[3]; re3(q, r);
    o[7] = T / P.m * r[0]; o[8] = T / P.m * r[1]; o[9] = T / P.m * r[2] - P.g;
    const double Jw[3] = {P.J[0] * w[0], P.J[1] * w[1], P.J[2] * w[2]};
    o[10] = (tau[0] - (w[1] * Jw[2] - w[2] * Jw[1])) / P.J[0];
    o[11] = (tau[1] - (w[2] * Jw[0] - w[0] * Jw[2])) / P.J[1];
    o[12] = (tau[2] - (w[0] * Jw[1] - w[1] * Jw[0])) / P.J[2];
  }
  // G = [df/dx df/du] (NX x NT), fully overwritten
  static void jac(const Params& P, const double* x, const double* u, double* G) {
    std::memset(G, 0, sizeof(double) * NX * NT);
    const double* q = x + 3; const double* w = x + 10;
    const double T = P.A[0][0] * u[0] + P.A[0][1] * u[1] + P.A[0][2] * u[2] + P.A[0][3] * u[3];
    for (int i = 0; i < 3; ++i) G[i * NT + 7 + i] = 1.0;
    fill_qdot_jac(q, w, G, NT, 3, 3, 10);
    fill_vdot_q(q, T, P.m, G, NT, 7, 3);
    const double jx = P.J[0], jy = P.J[1], jz = P.J[2];
    G[10 * NT + 11] = -(jz - jy) * w[2] / jx; G[10 * NT + 12] = -(jz - jy) * w[1] / jx;
    G[11 * NT + 10] = -(jx - jz) * w[2] / jy; G[11 * NT + 12] = -(jx - jz) * w[0] / jy;
    G[12 * NT + 10] = -(jy - jx) * w[1] / jz; G[12 * NT + 11] = -(jy - jx) * w[0] / jz;
    double r[3]; re3(q, r);
    for (int j = 0; j < 4; ++j) {
      for (int i = 0; i < 3; ++i) G[(7 + i) * NT + 13 + j] = P.A[0][j] * r[i] / P.m;
      for (int i = 0; i < 3; ++i) G[(10 + i) * NT + 13 + j] = P.A[1 + i][j] / P.J[i];
    }
  }
  // out (NX x NC) = A_c D + [0 B_c] on the CI columns, D (NX x NC)
  static void apply(const Params& P, const double* x, const double* u, const double* D, double* out) {
    constexpr int C = NC;
    const double* q = x + 3; const double* w = x + 10;
    const double T = P.A[0][0] * u[0] + P.A[0][1] * u[1] + P.A[0][2] * u[2] + P.A[0][3] * u[3];
    double Om[4][4], Xi[4][3], dR[3][4], r[3];
    qdot_mats(q, w, Om, Xi);
    dre3(q, 2.0 * T / P.m, dR);
    re3(q, r);
    const double jx = P.J[0], jy = P.J[1], jz = P.J[2];
    const double W[3][3] = {{0, -(jz - jy) * w[2] / jx, -(jz - jy) * w[1] / jx},
                            {-(jx - jz) * w[2] / jy, 0, -(jx - jz) * w[0] / jy},
                            {-(jy - jx) * w[1] / jz, -(jy - jx) * w[0] / jz, 0}};
    apply_pqv<C>(Om, Xi, dR, D, out);
    const double* Dw = D + 10 * C;
    for (int i = 0; i < 3; ++i)
      for (int b = 0; b < C; ++b)
        out[(10 + i) * C + b] = W[i][0] * Dw[b] + W[i][1] * Dw[C + b] + W[i][2] * Dw[2 * C + b];
    for (int a = 0; a < 4; ++a)
      for (int i = 0; i < 3; ++i) {
        out[(7 + i) * C + 7 + a] += P.A[0][a] * r[i] / P.m;
        out[(10 + i) * C + 7 + a] += P.A[1 + i][a] / P.J[i];
      }
  }
  // out (NX) = A_c' mu
  static void applyT(const Params& P, const double* x, const double* u, const double* mu, double* out) {
    const double* q = x + 3; const double* w = x + 10;
    const double T = P.A[0][0] * u[0] + P.A[0][1] * u[1] + P.A[0][2] * u[2] + P.A[0][3] * u[3];
    double Om[4][4], Xi[4][3], dR[3][4];
    qdot_mats(q, w, Om, Xi);
    dre3(q, 2.0 * T / P.m, dR);
    const double jx = P.J[0], jy = P.J[1], jz = P.J[2];
    const double W[3][3] = {{0, -(jz - jy) * w[2] / jx, -(jz - jy) * w[1] / jx},
                            {-(jx - jz) * w[2] / jy, 0, -(jx - jz) * w[0] / jy},
                            {-(jy - jx) * w[1] / jz, -(jy - jx) * w[0] / jz, 0}};
    applyT_pqv(Om, dR, mu, out);
    for (int k = 0; k < 3; ++k) {
      double s = 0.0;
      for (int i = 0; i < 4; ++i) s += Xi[i][k] * mu[3 + i];
      for (int i = 0; i < 3; ++i) s += W[i][k] * mu[10 + i];
      out[10 + k] = s;
    }
  }
  // H += mu' d2f/dz2 (NT x NT)
  static void hess(const Params& P, const double* x, const double* u, const double* mu, double* H) {
    const double* q = x + 3; const double* w = x + 10;
    (void)w;
    const double T = P.A[0][0] * u[0] + P.A[0][1] * u[1] + P.A[0][2] * u[2] + P.A[0][3] * u[3];
    hess_qdot(mu + 3, H, NT, 3, 10);
    // thrust enters as T = A[0] . u: d2/dq du_j = A[0][j] * (1/m) ds; use per-input scaled copy
    {
      const double* mv = mu + 7;
      const double d2[4][4] = {{mv[2], -mv[1], mv[0], 0}, {-mv[1], -mv[2], 0, mv[0]},
                               {mv[0], 0, -mv[2], mv[1]}, {0, mv[0], mv[1], mv[2]}};
      const double ds[4] = {mv[0] * q[2] - mv[1] * q[1] + mv[2] * q[0], mv[0] * q[3] - mv[1] * q[0] - mv[2] * q[1],
                            mv[0] * q[0] + mv[1] * q[3] - mv[2] * q[2], mv[0] * q[1] + mv[1] * q[2] + mv[2] * q[3]};
      for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j) H[(3 + i) * NT + 3 + j] += 2.0 * T / P.m * d2[i][j];
      for (int a = 0; a < 4; ++a)
        for (int j = 0; j < 4; ++j) {
          const double v = 2.0 / P.m * P.A[0][a] * ds[j];
          H[(3 + j) * NT + 13 + a] += v;
          H[(13 + a) * NT + 3 + j] += v;
        }
    }
    const double nu0 = mu[10] / P.J[0], nu1 = mu[11] / P.J[1], nu2 = mu[12] / P.J[2];
    const double jx = P.J[0], jy = P.J[1], jz = P.J[2];
    const double hyz = -nu0 * (jz - jy), hxz = -nu1 * (jx - jz), hxy = -nu2 * (jy - jx);
    H[11 * NT + 12] += hyz; H[12 * NT + 11] += hyz;
    H[10 * NT + 12] += hxz; H[12 * NT + 10] += hxz;
    H[10 * NT + 11] += hxy; H[11 * NT + 10] += hxy;
  }
};
constexpr int Rotor::CI[];

struct Ctbr {
  static constexpr int NX = 10, NU = 4, NT = 14, NC = 8;
  static constexpr int CI[NC] = {3, 4, 5, 6, 10, 11, 12, 13};
  static void f(const Params& P, const double* x, const double* u, double* o) {
    const double* q = x + 3;
    o[0] = x[7]; o[1] = x[8]; o[2] = x[9];
    qdot(q, u + 1, o + 3);
    double r[3]; re3(q, r);
    o[7] = u[0] / P.m * r[0]; o[8] = u[0] / P.m * r[1]; o[9] = u[0] / P.m * r[2] - P.g;
  }
  static void jac(const Params& P, const double* x, const double* u, double* G) {
    std::memset(G, 0, sizeof(double) * NX * NT);
    const double* q = x + 3;
    for (int i = 0; i < 3; ++i) G[i * NT + 7 + i] = 1.0;
    fill_qdot_jac(q, u + 1, G, NT, 3, 3, 11);
    fill_vdot_q(q, u[0], P.m, G, NT, 7, 3);
    double r[3]; re3(q, r);
    for (int i = 0; i < 3; ++i) G[(7 + i) * NT + 10] = r[i] / P.m;
  }
  static void apply(const Params& P, const double* x, const double* u, const double* D, double* out) {
    constexpr int C = NC;
    const double* q = x + 3;
    double Om[4][4], Xi[4][3], dR[3][4], r[3];
    qdot_mats(q, u + 1, Om, Xi);
    dre3(q, 2.0 * u[0] / P.m, dR);
    re3(q, r);
    const double *Dq = D + 3 * C, *Dv = D + 7 * C;
    for (int i = 0; i < 3; ++i)
      for (int b = 0; b < C; ++b) out[i * C + b] = Dv[i * C + b];
    for (int i = 0; i < 4; ++i)
      for (int b = 0; b < C; ++b)
        out[(3 + i) * C + b] = Om[i][0] * Dq[b] + Om[i][1] * Dq[C + b] + Om[i][2] * Dq[2 * C + b] + Om[i][3] * Dq[3 * C + b];
    for (int i = 0; i < 3; ++i)
      for (int b = 0; b < C; ++b)
        out[(7 + i) * C + b] = dR[i][0] * Dq[b] + dR[i][1] * Dq[C + b] + dR[i][2] * Dq[2 * C + b] + dR[i][3] * Dq[3 * C + b];
    for (int i = 0; i < 4; ++i)
      for (int k = 0; k < 3; ++k) out[(3 + i) * C + 5 + k] += Xi[i][k];
    for (int i = 0; i < 3; ++i) out[(7 + i) * C + 4] += r[i] / P.m;
  }
  static void applyT(const Params& P, const double* x, const double* u, const double* mu, double* out) {
    const double* q = x + 3;
    double Om[4][4], Xi[4][3], dR[3][4];
    qdot_mats(q, u + 1, Om, Xi);
    dre3(q, 2.0 * u[0] / P.m, dR);
    applyT_pqv(Om, dR, mu, out);
  }
  static void hess(const Params& P, const double* x, const double* u, const double* mu, double* H) {
    const double* q = x + 3;
    hess_qdot(mu + 3, H, NT, 3, 11);
    const int it[1] = {10};
    hess_vdot(q, mu + 7, u[0], P.m, H, NT, 3, it, 1);
  }
};
constexpr int Ctbr::CI[];

// CTBR commands through the world's first-order body-rate loop (quadrace.rate_controller.RateController with its
// gyroscopic feed-forward: omega' = K (omega_cmd - omega) exactly while the rotors do not saturate).
// x = [p, q, v, omega] (13), u = [T (N, collective), omega_cmd (3, rad/s)]; K = P.K (1/s, per body axis).
struct CtbrLoop {
  static constexpr int NX = 13, NU = 4, NT = 17, NC = 11;
  // q, omega and every input: omega_cmd reaches omega (linearly) and omega curves q' within an RK4 step
  static constexpr int CI[NC] = {3, 4, 5, 6, 10, 11, 12, 13, 14, 15, 16};
  static void f(const Params& P, const double* x, const double* u, double* o) {
    const double* q = x + 3; const double* w = x + 10;
    o[0] = x[7]; o[1] = x[8]; o[2] = x[9];
    qdot(q, w, o + 3);
    double r[3]; re3(q, r);
    o[7] = u[0] / P.m * r[0]; o[8] = u[0] / P.m * r[1]; o[9] = u[0] / P.m * r[2] - P.g;
    for (int i = 0; i < 3; ++i) o[10 + i] = P.K[i] * (u[1 + i] - w[i]);
  }
  static void jac(const Params& P, const double* x, const double* u, double* G) {
    std::memset(G, 0, sizeof(double) * NX * NT);
    const double* q = x + 3; const double* w = x + 10;
    for (int i = 0; i < 3; ++i) G[i * NT + 7 + i] = 1.0;
    fill_qdot_jac(q, w, G, NT, 3, 3, 10);
    fill_vdot_q(q, u[0], P.m, G, NT, 7, 3);
    double r[3]; re3(q, r);
    for (int i = 0; i < 3; ++i) {
      G[(7 + i) * NT + 13] = r[i] / P.m;
      G[(10 + i) * NT + 10 + i] = -P.K[i];
      G[(10 + i) * NT + 14 + i] = P.K[i];
    }
  }
  static void apply(const Params& P, const double* x, const double* u, const double* D, double* out) {
    constexpr int C = NC;
    const double* q = x + 3; const double* w = x + 10;
    double Om[4][4], Xi[4][3], dR[3][4], r[3];
    qdot_mats(q, w, Om, Xi);
    dre3(q, 2.0 * u[0] / P.m, dR);
    re3(q, r);
    apply_pqv<C>(Om, Xi, dR, D, out);
    const double* Dw = D + 10 * C;
    for (int i = 0; i < 3; ++i)
      for (int b = 0; b < C; ++b) out[(10 + i) * C + b] = -P.K[i] * Dw[i * C + b];
    for (int i = 0; i < 3; ++i) {  // B_c on the input columns (CI positions 7..10)
      out[(7 + i) * C + 7] += r[i] / P.m;
      out[(10 + i) * C + 8 + i] += P.K[i];
    }
  }
  static void applyT(const Params& P, const double* x, const double* u, const double* mu, double* out) {
    const double* q = x + 3; const double* w = x + 10;
    double Om[4][4], Xi[4][3], dR[3][4];
    qdot_mats(q, w, Om, Xi);
    dre3(q, 2.0 * u[0] / P.m, dR);
    applyT_pqv(Om, dR, mu, out);
    for (int k = 0; k < 3; ++k) {
      double s = -P.K[k] * mu[10 + k];
      for (int i = 0; i < 4; ++i) s += Xi[i][k] * mu[3 + i];
      out[10 + k] = s;
    }
  }
  static void hess(const Params& P, const double* x, const double* u, const double* mu, double* H) {
    const double* q = x + 3;
    hess_qdot(mu + 3, H, NT, 3, 10);
    const int it[1] = {13};
    hess_vdot(q, mu + 7, u[0], P.m, H, NT, 3, it, 1);  // omega' is linear: no curvature
  }
};
constexpr int CtbrLoop::CI[];

// CTBR commands through the world's rate loop AND its motor lag (quadrace.rate_controller.RateController, then
// the rotors' first-order lag tau_m = P.tm). The mixer is linear and every rotor has the same lag, so the
// wrench [T, tau] itself lags the loop's commanded wrench (the world lags rotor speed, thrust = k Omega^2: this
// first-order thrust lag is its linearization; rotor saturation is not modelled):
//   omega' = J^-1 (tau - omega x J omega),  T' = (T_cmd - T) / tm,
//   tau'   = (J K (omega_cmd - omega) + omega x J omega - tau) / tm.
// x = [p, q, v, omega, T (N), tau (3, N m)] (17), u = [T_cmd (N), omega_cmd (3, rad/s)]: the world's command.
struct CtbrLag {
  static constexpr int NX = 17, NU = 4, NT = 21, NC = 15;
  static constexpr int CI[NC] = {3, 4, 5, 6, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20};
  // gyroscopic term c = omega x J omega and its Jacobian dc/domega
  static void gyro(const Params& P, const double* w, double* c, double dC[3][3]) {
    const double jx = P.J[0], jy = P.J[1], jz = P.J[2];
    c[0] = (jz - jy) * w[1] * w[2]; c[1] = (jx - jz) * w[2] * w[0]; c[2] = (jy - jx) * w[0] * w[1];
    if (dC) {
      dC[0][0] = 0; dC[0][1] = (jz - jy) * w[2]; dC[0][2] = (jz - jy) * w[1];
      dC[1][0] = (jx - jz) * w[2]; dC[1][1] = 0; dC[1][2] = (jx - jz) * w[0];
      dC[2][0] = (jy - jx) * w[1]; dC[2][1] = (jy - jx) * w[0]; dC[2][2] = 0;
    }
  }
  static void f(const Params& P, const double* x, const double* u, double* o) {
    const double* q = x + 3; const double* w = x + 10; const double T = x[13]; const double* tau = x + 14;
    o[0] = x[7]; o[1] = x[8]; o[2] = x[9];
    qdot(q, w, o + 3);
    double r[3]; re3(q, r);
    o[7] = T / P.m * r[0]; o[8] = T / P.m * r[1]; o[9] = T / P.m * r[2] - P.g;
    double c[3]; gyro(P, w, c, nullptr);
    for (int i = 0; i < 3; ++i) o[10 + i] = (tau[i] - c[i]) / P.J[i];
    o[13] = (u[0] - T) / P.tm;
    for (int i = 0; i < 3; ++i) o[14 + i] = (P.J[i] * P.K[i] * (u[1 + i] - w[i]) + c[i] - tau[i]) / P.tm;
  }
  // the linearization's pieces at x, shared by jac / apply / applyT: Aw = d omega' / d omega, At = d tau' / d omega
  struct Lin {
    double Om[4][4], Xi[4][3], dR[3][4], r[3], Aw[3][3], At[3][3];
    Lin(const Params& P, const double* x) {
      const double* q = x + 3;
      qdot_mats(q, x + 10, Om, Xi);
      dre3(q, 2.0 * x[13] / P.m, dR);
      re3(q, r);
      double c[3], dC[3][3];
      gyro(P, x + 10, c, dC);
      for (int i = 0; i < 3; ++i)
        for (int k = 0; k < 3; ++k) {
          Aw[i][k] = -dC[i][k] / P.J[i];
          At[i][k] = (dC[i][k] - (i == k ? P.J[i] * P.K[i] : 0.0)) / P.tm;
        }
    }
  };
  static void jac(const Params& P, const double* x, const double* u, double* G) {
    std::memset(G, 0, sizeof(double) * NX * NT);
    const double* q = x + 3; const double* w = x + 10;
    const Lin L(P, x);
    for (int i = 0; i < 3; ++i) G[i * NT + 7 + i] = 1.0;
    fill_qdot_jac(q, w, G, NT, 3, 3, 10);
    fill_vdot_q(q, x[13], P.m, G, NT, 7, 3);
    for (int i = 0; i < 3; ++i) {
      G[(7 + i) * NT + 13] = L.r[i] / P.m;
      for (int k = 0; k < 3; ++k) {
        G[(10 + i) * NT + 10 + k] = L.Aw[i][k];
        G[(14 + i) * NT + 10 + k] = L.At[i][k];
      }
      G[(10 + i) * NT + 14 + i] = 1.0 / P.J[i];
      G[(14 + i) * NT + 14 + i] = -1.0 / P.tm;
      G[(14 + i) * NT + 18 + i] = P.J[i] * P.K[i] / P.tm;
    }
    G[13 * NT + 13] = -1.0 / P.tm;
    G[13 * NT + 17] = 1.0 / P.tm;
    (void)u;
  }
  static void apply(const Params& P, const double* x, const double* u, const double* D, double* out) {
    constexpr int C = NC;
    const Lin L(P, x);
    apply_pqv<C>(L.Om, L.Xi, L.dR, D, out);
    const double *Dw = D + 10 * C, *DT = D + 13 * C, *Dt = D + 14 * C;
    for (int i = 0; i < 3; ++i)
      for (int b = 0; b < C; ++b) out[(7 + i) * C + b] += L.r[i] / P.m * DT[b];
    for (int i = 0; i < 3; ++i)
      for (int b = 0; b < C; ++b) {
        out[(10 + i) * C + b] = L.Aw[i][0] * Dw[b] + L.Aw[i][1] * Dw[C + b] + L.Aw[i][2] * Dw[2 * C + b] +
                                Dt[i * C + b] / P.J[i];
        out[(14 + i) * C + b] = L.At[i][0] * Dw[b] + L.At[i][1] * Dw[C + b] + L.At[i][2] * Dw[2 * C + b] -
                                Dt[i * C + b] / P.tm;
      }
    for (int b = 0; b < C; ++b) out[13 * C + b] = -DT[b] / P.tm;
    out[13 * C + 11] += 1.0 / P.tm;  // B_c on the input columns (CI positions 11..14)
    for (int i = 0; i < 3; ++i) out[(14 + i) * C + 12 + i] += P.J[i] * P.K[i] / P.tm;
    (void)u;
  }
  static void applyT(const Params& P, const double* x, const double* u, const double* mu, double* out) {
    const Lin L(P, x);
    applyT_pqv(L.Om, L.dR, mu, out);
    for (int k = 0; k < 3; ++k) {
      double s = 0.0;
      for (int i = 0; i < 4; ++i) s += L.Xi[i][k] * mu[3 + i];
      for (int i = 0; i < 3; ++i) s += L.Aw[i][k] * mu[10 + i] + L.At[i][k] * mu[14 + i];
      out[10 + k] = s;
    }
    out[13] = (L.r[0] * mu[7] + L.r[1] * mu[8] + L.r[2] * mu[9]) / P.m - mu[13] / P.tm;
    for (int i = 0; i < 3; ++i) out[14 + i] = mu[10 + i] / P.J[i] - mu[14 + i] / P.tm;
    (void)u;
  }
  static void hess(const Params& P, const double* x, const double* u, const double* mu, double* H) {
    const double* q = x + 3;
    hess_qdot(mu + 3, H, NT, 3, 10);
    const int it[1] = {13};
    hess_vdot(q, mu + 7, x[13], P.m, H, NT, 3, it, 1);
    // omega x J omega enters omega' (- / J) and tau' (+ / tm): its second derivatives are constants
    double a[3];
    for (int i = 0; i < 3; ++i) a[i] = -mu[10 + i] / P.J[i] + mu[14 + i] / P.tm;
    const double jx = P.J[0], jy = P.J[1], jz = P.J[2];
    const double hyz = a[0] * (jz - jy), hxz = a[1] * (jx - jz), hxy = a[2] * (jy - jx);
    H[11 * NT + 12] += hyz; H[12 * NT + 11] += hyz;
    H[10 * NT + 12] += hxz; H[12 * NT + 10] += hxz;
    H[10 * NT + 11] += hxy; H[11 * NT + 10] += hxy;
    (void)u;
  }
};
constexpr int CtbrLag::CI[];

// ---------------------------------------------------------------------------------------- discrete map
template <class M>
HOT inline void step(const Params& P, const double* x, const double* u, double* xn) {
  constexpr int NX = M::NX;
  const double h = P.dt;
  double k[NX];
  M::f(P, x, u, k);
  if (!P.rk4) {
    for (int i = 0; i < NX; ++i) xn[i] = x[i] + h * k[i];
    return;
  }
  double acc[NX], xs[NX];
  for (int i = 0; i < NX; ++i) { acc[i] = k[i]; xs[i] = x[i] + 0.5 * h * k[i]; }
  M::f(P, xs, u, k);
  for (int i = 0; i < NX; ++i) { acc[i] += 2 * k[i]; xs[i] = x[i] + 0.5 * h * k[i]; }
  M::f(P, xs, u, k);
  for (int i = 0; i < NX; ++i) { acc[i] += 2 * k[i]; xs[i] = x[i] + h * k[i]; }
  M::f(P, xs, u, k);
  for (int i = 0; i < NX; ++i) xn[i] = x[i] + h / 6.0 * (acc[i] + k[i]);
}

// Structure used throughout: p (0..2) and v (7..9) enter f only through p' = v, so the columns of every
// Jacobian w.r.t. p and v are known in closed form: dx+/dp = e_p, dx+/dv = e_v + h e_p, and the second
// derivatives vanish there. Only the NC "curvature" columns CI (q, omega, u) are computed densely.
constexpr int PV_OFF = 7;  // v_i = 7 + i, p_i = i in both models

template <class M>
struct Stages {
  static constexpr int NX = M::NX, NT = M::NT, NC = M::NC;
  double xs[4][NX];       // stage states
  double D[4][NX * NC];   // d xs_i / d z, columns CI only
};

// column type of tau: 0 position, 1 velocity, 2 dense (in CI)
template <class M>
constexpr int coltype(int c) {
  return c < 3 ? 0 : (c >= PV_OFF && c < PV_OFF + 3) ? 1 : 2;
}

// x+ and F = dx+/dz (NX x NT); optionally keeps the stages (for the second-order terms)
template <class M>
HOT void step_jac(const Params& P, const double* x, const double* u, double* xn, double* F, Stages<M>* S = nullptr) {
  constexpr int NX = M::NX, NT = M::NT, NC = M::NC;
  const double h = P.dt;
  double k[NX], xsl[NX];
  if (!P.rk4) {
    double G[NX * NT];
    M::f(P, x, u, k);
    M::jac(P, x, u, G);
    for (int i = 0; i < NX; ++i) xn[i] = x[i] + h * k[i];
    for (int i = 0; i < NX * NT; ++i) F[i] = h * G[i];
    for (int i = 0; i < NX; ++i) F[i * NT + i] += 1.0;
    if (S) {
      std::memcpy(S->xs[0], x, sizeof(double) * NX);
      for (int r = 0; r < NX; ++r)
        for (int b = 0; b < NC; ++b) S->D[0][r * NC + b] = (M::CI[b] == r) ? 1.0 : 0.0;
    }
    return;
  }
  static const double cs[4] = {0.0, 0.5, 0.5, 1.0};
  static const double ws[4] = {1.0, 2.0, 2.0, 1.0};
  double acc[NX * NC], kacc[NX], dk[NX * NC], Dl[NX * NC];
  std::memset(acc, 0, sizeof acc);
  std::memset(kacc, 0, sizeof kacc);
  for (int s = 0; s < 4; ++s) {
    double* D = S ? S->D[s] : Dl;
    double* xs = S ? S->xs[s] : xsl;
    // stage input: xs = x + c h k_prev, D = [I 0] + c h dk_prev (CI columns)
    for (int r = 0; r < NX; ++r)
      for (int b = 0; b < NC; ++b) D[r * NC + b] = (M::CI[b] == r) ? 1.0 : 0.0;
    if (s == 0) {
      std::memcpy(xs, x, sizeof(double) * NX);
    } else {
      const double a = cs[s] * h;
      for (int i = 0; i < NX; ++i) xs[i] = x[i] + a * k[i];
      for (int i = 0; i < NX * NC; ++i) D[i] += a * dk[i];
    }
    M::f(P, xs, u, k);
    M::apply(P, xs, u, D, dk);  // dk = A D + [0 B] on the CI columns
    for (int i = 0; i < NX * NC; ++i) acc[i] += ws[s] * dk[i];
    for (int i = 0; i < NX; ++i) kacc[i] += ws[s] * k[i];
  }
  for (int i = 0; i < NX; ++i) xn[i] = x[i] + h / 6.0 * kacc[i];
  std::memset(F, 0, sizeof(double) * NX * NT);
  for (int i = 0; i < 3; ++i) {
    F[i * NT + i] = 1.0;                          // d p+ / d p
    F[(PV_OFF + i) * NT + PV_OFF + i] = 1.0;      // d v+ / d v
    F[i * NT + PV_OFF + i] = h;                   // d p+ / d v
  }
  for (int r = 0; r < NX; ++r)
    for (int b = 0; b < NC; ++b) F[r * NT + M::CI[b]] = (M::CI[b] == r ? 1.0 : 0.0) + h / 6.0 * acc[r * NC + b];
}

// H += lam' d2 f_d / dz2 (NT x NT, only the CI x CI block is nonzero): second-order adjoint through the RK4
// stages, sum_i Dt_i' (mu_i' d2f(xs_i, u)) Dt_i with Dt_i = [D_i; 0 I] and mu_i the adjoint of slope k_i.
template <class M>
HOT void hess_from_stages(const Params& P, const Stages<M>& S, const double* u, const double* lam, double* H) {
  constexpr int NX = M::NX, NT = M::NT, NC = M::NC;
  const double h = P.dt;
  double Hc[NT * NT];
  static const double cs[4] = {0.0, 0.5, 0.5, 1.0};
  static const double ws[4] = {1.0, 2.0, 2.0, 1.0};
  const int ns = P.rk4 ? 4 : 1;
  double mu[4][NX];
  if (!P.rk4) {
    for (int i = 0; i < NX; ++i) mu[0][i] = h * lam[i];
  } else {
    for (int s = 3; s >= 0; --s) {
      for (int i = 0; i < NX; ++i) mu[s][i] = h / 6.0 * ws[s] * lam[i];
      if (s < 3) {  // + c_{s+1} h A_{s+1}' mu_{s+1}
        const double a = cs[s + 1] * h;
        double at[NX];
        M::applyT(P, S.xs[s + 1], u, mu[s + 1], at);
        for (int i = 0; i < NX; ++i) mu[s][i] += a * at[i];
      }
    }
  }
  // CI lists the state coordinates first (NCX of them), then the inputs, whose rows of Dt are identity rows:
  // W = Hs Dr = Hs[:, x] D[x, :] + Hs[:, u];  Dr' W = D[x, :]' W[x, :] + W[u, :]  (upper triangle only)
  constexpr int NCX = NC - M::NU;
  double Hacc[NC * NC];
  std::memset(Hacc, 0, sizeof Hacc);
  for (int s = 0; s < ns; ++s) {
    std::memset(Hc, 0, sizeof Hc);
    M::hess(P, S.xs[s], u, mu[s], Hc);
    if (s == 0) {  // D_0 = [I 0] on the CI columns (the stage input is x itself): Dt_0' Hs Dt_0 = Hs
      for (int a = 0; a < NC; ++a)
        for (int c = a; c < NC; ++c) Hacc[a * NC + c] += Hc[M::CI[a] * NT + M::CI[c]];
      continue;
    }
    // dense fixed-size loops (no zero tests): the same sums in the same order, vectorized over c / j
    double Dx[NCX * NC], W[NC * NC];
    for (int a = 0; a < NCX; ++a)
      for (int c = 0; c < NC; ++c) Dx[a * NC + c] = S.D[s][M::CI[a] * NC + c];
    for (int a = 0; a < NC; ++a) {
      const double* Ha = Hc + M::CI[a] * NT;
      double wa[NC];
      for (int c = 0; c < NC; ++c) wa[c] = c >= NCX ? Ha[M::CI[c]] : 0.0;
      for (int b = 0; b < NCX; ++b) {
        const double hv = Ha[M::CI[b]];
        const double* db = Dx + b * NC;
        for (int c = 0; c < NC; ++c) wa[c] += hv * db[c];
      }
      for (int c = 0; c < NC; ++c) W[a * NC + c] = wa[c];
    }
    for (int i = 0; i < NC; ++i) {  // row i of Hacc (lower triangle unused) in registers
      double r[NC];
      for (int j = 0; j < NC; ++j) r[j] = Hacc[i * NC + j];
      for (int a = 0; a < NCX; ++a) {
        const double d = Dx[a * NC + i];
        for (int j = 0; j < NC; ++j) r[j] += d * W[a * NC + j];
      }
      if (i >= NCX)
        for (int j = 0; j < NC; ++j) r[j] += W[i * NC + j];
      for (int j = 0; j < NC; ++j) Hacc[i * NC + j] = r[j];
    }
  }
  for (int i = 0; i < NC; ++i)
    for (int j = i; j < NC; ++j) {
      H[M::CI[i] * NT + M::CI[j]] += Hacc[i * NC + j];
      if (j != i) H[M::CI[j] * NT + M::CI[i]] += Hacc[i * NC + j];
    }
}

template <class M>
void step_hess(const Params& P, const double* x, const double* u, const double* lam, double* H) {
  Stages<M> S;
  double xn[M::NX], F[M::NX * M::NT];
  step_jac<M>(P, x, u, xn, F, &S);
  hess_from_stages<M>(P, S, u, lam, H);
}

// Q += F'VF, q += F'v over tau columns >= c0, using the structure of F's p/v columns (see above). The dense
// (CI x CI) part is computed with row-wise axpys over contiguous CI-column arrays (vectorizes), in the same
// summation order as the dot products it replaced.
template <class M, int B0>
HOT inline void add_FtVF_impl(const double* F, const double* V, const double* v, double h, int c0, double* Q,
                              double* q) {
  constexpr int NX = M::NX, NT = M::NT, NC = M::NC;
  double Fc[NX][NC], VFc[NX][NC], Qc[NC][NC], qc[NC];
  for (int j = 0; j < NX; ++j)
    for (int b = B0; b < NC; ++b) Fc[j][b] = F[j * NT + M::CI[b]];
  for (int i = 0; i < NX; ++i) {
    double r[NC] = {0};
    for (int j = 0; j < NX; ++j) {
      const double vij = V[i * NX + j];
      for (int b = B0; b < NC; ++b) r[b] += vij * Fc[j][b];
    }
    for (int b = B0; b < NC; ++b) VFc[i][b] = r[b];
  }
  for (int a = B0; a < NC; ++a) {
    double r[NC] = {0};
    for (int j = 0; j < NX; ++j) {
      const double fja = Fc[j][a];
      for (int b = B0; b < NC; ++b) r[b] += fja * VFc[j][b];
    }
    for (int b = B0; b < NC; ++b) Qc[a][b] = r[b];
  }
  {
    double r[NC] = {0};
    for (int j = 0; j < NX; ++j) {
      const double vj = v[j];
      for (int b = B0; b < NC; ++b) r[b] += Fc[j][b] * vj;
    }
    for (int b = B0; b < NC; ++b) qc[b] = r[b];
  }
  if (B0 == 0) {  // rows of the p/v columns of F (e_p, e_v + h e_p): rows of VF, against every column
    double VF[NX][NT];
    for (int i = 0; i < NX; ++i) {
      for (int c = 0; c < 3; ++c) VF[i][c] = V[i * NX + c];
      for (int c = PV_OFF; c < PV_OFF + 3; ++c) VF[i][c] = V[i * NX + c] + h * V[i * NX + c - PV_OFF];
      for (int b = 0; b < NC; ++b) VF[i][M::CI[b]] = VFc[i][b];
    }
    for (int ri = 0; ri < 6; ++ri) {
      const int r = ri < 3 ? ri : PV_OFF + ri - 3;
      double g[NT];
      if (ri < 3)
        for (int c = 0; c < NT; ++c) g[c] = VF[r][c];
      else
        for (int c = 0; c < NT; ++c) g[c] = VF[r][c] + h * VF[r - PV_OFF][c];
      for (int b = 0; b < NC; ++b) {
        const int c = M::CI[b];
        Q[r * NT + c] += g[c];
        Q[c * NT + r] += g[c];
      }
      for (int rj = ri; rj < 6; ++rj) {
        const int c = rj < 3 ? rj : PV_OFF + rj - 3;
        Q[r * NT + c] += g[c];
        if (c != r) Q[c * NT + r] += g[c];
      }
      q[r] += ri < 3 ? v[r] : v[r] + h * v[r - PV_OFF];
    }
  }
  for (int a = B0; a < NC; ++a) {
    const int ca = M::CI[a];
    Q[ca * NT + ca] += Qc[a][a];
    for (int b = a + 1; b < NC; ++b) {
      const int cb = M::CI[b];
      Q[ca * NT + cb] += Qc[a][b];
      Q[cb * NT + ca] += Qc[a][b];
    }
    q[ca] += qc[a];
  }
  (void)c0;
}
// c0 is 0 (all columns) or NX (input columns only: at t = 0, where dx_0 = 0)
template <class M>
HOT inline void add_FtVF(const double* F, const double* V, const double* v, double h, int c0, double* Q, double* q) {
  if (c0 == 0) add_FtVF_impl<M, 0>(F, V, v, h, c0, Q, q);
  else add_FtVF_impl<M, M::NC - M::NU>(F, V, v, h, c0, Q, q);
}

// ---------------------------------------------------------------------------------------- small linear algebra
// in-place Cholesky of the n x n matrix at A (stride ld); false if not positive definite
inline bool chol(double* A, int n, int ld) {
  for (int j = 0; j < n; ++j) {
    double d = A[j * ld + j];
    for (int k = 0; k < j; ++k) d -= A[j * ld + k] * A[j * ld + k];
    if (!(d > 0.0) || !std::isfinite(d)) return false;
    d = std::sqrt(d);
    A[j * ld + j] = d;
    for (int i = j + 1; i < n; ++i) {
      double s = A[i * ld + j];
      for (int k = 0; k < j; ++k) s -= A[i * ld + k] * A[j * ld + k];
      A[i * ld + j] = s / d;
    }
  }
  return true;
}
// solve (L L') y = b in place
inline void chol_solve(const double* L, int n, int ld, double* b) {
  for (int i = 0; i < n; ++i) {
    double s = b[i];
    for (int k = 0; k < i; ++k) s -= L[i * ld + k] * b[k];
    b[i] = s / L[i * ld + i];
  }
  for (int i = n - 1; i >= 0; --i) {
    double s = b[i];
    for (int k = i + 1; k < n; ++k) s -= L[k * ld + i] * b[k];
    b[i] = s / L[i * ld + i];
  }
}

// K_f = -(L L')^-1 Q[ux rows fidx, x cols] for all NX columns at once: the same operations per column as
// chol_solve, as row operations (vectorized over the columns); clamped rows of K zero
template <int NX, int NT>
inline void gain_rows(const double* L, int nf, const int* fidx, const double* Q, double* K) {
  constexpr int NU = NT - NX;
  double R[NU][NX];
  for (int a = 0; a < nf; ++a)
    for (int j = 0; j < NX; ++j) R[a][j] = -Q[(NX + fidx[a]) * NT + j];
  for (int i = 0; i < nf; ++i) {
    for (int k = 0; k < i; ++k) {
      const double l = L[i * 4 + k];
      for (int j = 0; j < NX; ++j) R[i][j] -= l * R[k][j];
    }
    const double d = L[i * 4 + i];
    for (int j = 0; j < NX; ++j) R[i][j] /= d;
  }
  for (int i = nf - 1; i >= 0; --i) {
    for (int k = i + 1; k < nf; ++k) {
      const double l = L[k * 4 + i];
      for (int j = 0; j < NX; ++j) R[i][j] -= l * R[k][j];
    }
    const double d = L[i * 4 + i];
    for (int j = 0; j < NX; ++j) R[i][j] /= d;
  }
  std::memset(K, 0, sizeof(double) * NU * NX);
  for (int a = 0; a < nf; ++a)
    for (int j = 0; j < NX; ++j) K[fidx[a] * NX + j] = R[a][j];
}

// Value update after the feedback gains (exact when unregularized: Quu_ff K_f = -Qux_f, Quu_f. k = -q_u,f):
// V = Qxx + Qux'K (symmetrized, row-wise so it vectorizes; upper triangle mirrored), v = qx + Qux'k.
// with_V = false computes v only (t = 0, where V is not needed).
template <int NX, int NT>
inline void value_rows(const double* Q, const double* q, const double* Kt, const double* kt, bool with_V,
                       double* V, double* v) {
  constexpr int NU = NT - NX;
  for (int i = 0; i < NX; ++i) {
    if (with_V) {
      double r[NX];
      for (int j = 0; j < NX; ++j) {
        double s = Q[i * NT + j];
        for (int l = 0; l < NU; ++l) s += 0.5 * (Q[(NX + l) * NT + i] * Kt[l * NX + j] + Kt[l * NX + i] * Q[(NX + l) * NT + j]);
        r[j] = s;
      }
      for (int j = i; j < NX; ++j) {
        V[i * NX + j] = r[j];
        V[j * NX + i] = r[j];
      }
    }
    double s = q[i];
    for (int l = 0; l < NU; ++l) s += Q[(NX + l) * NT + i] * kt[l];
    v[i] = s;
  }
}

// Box QP  min 0.5 x'Hx + g'x  s.t. lo <= x <= hi  (n <= 4) by projected Newton (Tassa et al. 2014).
// x: start in, solution out. free[i]: not clamped at the solution. L, fidx, nf: Cholesky of H on the free
// set (for the feedback gains). Returns false if H restricted to a free set is not positive definite.
HOT inline bool boxqp(const double* H, const double* g, const double* lo, const double* hi, int n, int maxit, double* x,
                  bool* freev, double* L, int* fidx, int* nf) {
  for (int i = 0; i < n; ++i) x[i] = std::min(std::max(x[i], lo[i]), hi[i]);
  auto obj = [&](const double* y) {
    double v = 0.0;
    for (int i = 0; i < n; ++i) {
      double hy = 0.0;
      for (int j = 0; j < n; ++j) hy += H[i * n + j] * y[j];
      v += y[i] * (0.5 * hy + g[i]);
    }
    return v;
  };
  double grad[4];
  for (int it = 0; it <= maxit; ++it) {
    for (int i = 0; i < n; ++i) {
      double s = g[i];
      for (int j = 0; j < n; ++j) s += H[i * n + j] * x[j];
      grad[i] = s;
    }
    int m = 0;
    for (int i = 0; i < n; ++i) {
      const bool cl = (x[i] <= lo[i] && grad[i] > 0.0) || (x[i] >= hi[i] && grad[i] < 0.0);
      freev[i] = !cl;
      if (!cl) fidx[m++] = i;
    }
    *nf = m;
    if (m == 0) return true;
    for (int a = 0; a < m; ++a)
      for (int b = 0; b < m; ++b) L[a * 4 + b] = H[fidx[a] * n + fidx[b]];
    if (!chol(L, m, 4)) return false;
    if (it == maxit) return true;
    double d[4];
    for (int a = 0; a < m; ++a) d[a] = -grad[fidx[a]];
    chol_solve(L, m, 4, d);
    double dmax = 0.0, xmax = 1.0;
    for (int a = 0; a < m; ++a) dmax = std::max(dmax, std::fabs(d[a]));
    for (int i = 0; i < n; ++i) xmax = std::max(xmax, std::fabs(x[i]));
    if (dmax <= 1e-13 * xmax) return true;
    // projected Armijo line search along the arc
    const double f0 = obj(x);
    double step = 1.0, xn[4];
    bool ok = false;
    for (int ls = 0; ls < 30; ++ls) {
      for (int i = 0; i < n; ++i) xn[i] = x[i];
      for (int a = 0; a < m; ++a) xn[fidx[a]] = std::min(std::max(x[fidx[a]] + step * d[a], lo[fidx[a]]), hi[fidx[a]]);
      double dec = 0.0;
      for (int i = 0; i < n; ++i) dec += grad[i] * (xn[i] - x[i]);
      if (obj(xn) - f0 <= 0.1 * dec) { ok = true; break; }
      step *= 0.5;
    }
    if (!ok) return true;  // no progress possible at this precision
    for (int i = 0; i < n; ++i) x[i] = xn[i];
  }
  return true;
}

template <class T>
inline bool all_finite(const T* p, long n) {
  for (long i = 0; i < n; ++i)
    if (!std::isfinite((double)p[i])) return false;
  return true;
}

// ---------------------------------------------------------------------------------------- one problem
template <class M>
struct Problem {
  static constexpr int NX = M::NX, NU = M::NU, NT = M::NT;
  int N;
  mutable double Jabs = 0.0;
  bool diag = false;
  // round32: the iterates are kept representable in float32 (the returned dtype), so that the residual, active
  // set, cost and x describe the returned tensor itself; last_rnd: max |rounding| of forward()'s inputs
  bool round32 = false;
  double last_rnd = 0.0;
  double lo_at[M::NU], hi_at[M::NU];  // the bounds as the iterate holds them (representable())

  void set_rounding(const Params& P, bool r32) {
    round32 = r32;
    for (int i = 0; i < NU; ++i) {
      lo_at[i] = representable(P.lo[i], P.lo[i], P.hi[i]);
      hi_at[i] = representable(P.hi[i], P.lo[i], P.hi[i]);
    }
  }
  std::vector<double> C, c, x, u, F, g, K, k, xt, ut, lam, gu;
  explicit Problem(int n) : N(n), C(n * NT * NT), c(n * NT), x(n * NX), u(n * NU), F(n * NX * NT), g(n * NT),
                            K(n * NU * NX), k(n * NU), xt(n * NX), ut(n * NU), lam(n * NX), gu(n * NU) {}

  template <class T>
  bool load_cost(const T* Cin, int dense, const T* cin, int B, int b) {
    bool ok = true;
    diag = !dense;
    for (int t = 0; t < N; ++t) {
      double* Ct = &C[t * NT * NT];
      const long base = (long)t * B + b;
      if (dense) {
        const T* src = Cin + base * NT * NT;
        for (int i = 0; i < NT; ++i)
          for (int j = 0; j < NT; ++j) Ct[i * NT + j] = 0.5 * ((double)src[i * NT + j] + (double)src[j * NT + i]);
        ok = ok && all_finite(src, NT * NT);
      } else {
        const T* src = Cin + base * NT;
        std::memset(Ct, 0, sizeof(double) * NT * NT);
        for (int i = 0; i < NT; ++i) Ct[i * NT + i] = (double)src[i];
        ok = ok && all_finite(src, NT);
      }
      const T* cs = cin + base * NT;
      for (int i = 0; i < NT; ++i) c[t * NT + i] = (double)cs[i];
      ok = ok && all_finite(cs, NT);
    }
    return ok;
  }

  // v as the iterate keeps it: itself, or (round32) the nearest float32 value inside [lo, hi]
  double representable(double v, double lo, double hi) const {
    if (!round32) return v;
    float r = (float)v;
    if ((double)r > hi) r = std::nextafter(r, -INFINITY);
    if ((double)r < lo) r = std::nextafter(r, INFINITY);
    return (double)r;
  }

  double stage_cost(int t, const double* xx, const double* uu) const {
    double tau[NT];
    for (int i = 0; i < NX; ++i) tau[i] = xx[i];
    for (int i = 0; i < NU; ++i) tau[NX + i] = uu[i];
    const double* Ct = &C[t * NT * NT];
    const double* ct = &c[t * NT];
    double v = 0.0, va = 0.0;
    for (int i = 0; i < NT; ++i) {
      double s = 0.0;
      if (diag) s = Ct[i * NT + i] * tau[i];
      else
        for (int j = 0; j < NT; ++j) s += Ct[i * NT + j] * tau[j];
      v += tau[i] * (0.5 * s + ct[i]);
      va += std::fabs(tau[i] * 0.5 * s) + std::fabs(tau[i] * ct[i]);
    }
    Jabs += va;  // magnitude of the summed terms: the rounding level of the cost
    return v;
  }

  // x rolled out from x0 with u; total cost
  double rollout(const Params& P, const double* x0, const double* uu, double* xx) const {
    std::memcpy(xx, x0, sizeof(double) * NX);
    double J = 0.0;
    Jabs = 0.0;
    for (int t = 0; t < N; ++t) {
      J += stage_cost(t, xx + t * NX, uu + t * NU);
      if (t < N - 1) step<M>(P, xx + t * NX, uu + t * NU, xx + (t + 1) * NX);
    }
    return J;
  }

  // F_t (t < N-1) and g_t = C_t tau_t + c_t at (x, u); optionally the RK4 stages (for the Hessian)
  void linearize(const Params& P, Stages<M>* st = nullptr) {
    double xn[NX];
    for (int t = 0; t < N; ++t) {
      double tau[NT];
      for (int i = 0; i < NX; ++i) tau[i] = x[t * NX + i];
      for (int i = 0; i < NU; ++i) tau[NX + i] = u[t * NU + i];
      const double* Ct = &C[t * NT * NT];
      for (int i = 0; i < NT; ++i) {
        double s = c[t * NT + i];
        if (diag) s += Ct[i * NT + i] * tau[i];
        else
          for (int j = 0; j < NT; ++j) s += Ct[i * NT + j] * tau[j];
        g[t * NT + i] = s;
      }
      if (t < N - 1) step_jac<M>(P, &x[t * NX], &u[t * NU], xn, &F[t * NX * NT], st ? st + t : nullptr);
    }
  }

  // costates lam_t and the input gradients gu_t = dJ/du_t at (x, u) (needs linearize())
  void costates() {
    double lnext[NX];
    for (int t = N - 1; t >= 0; --t) {
      double* gut = &gu[t * NU];
      for (int i = 0; i < NU; ++i) gut[i] = g[t * NT + NX + i];
      double* lt = &lam[t * NX];
      for (int i = 0; i < NX; ++i) lt[i] = g[t * NT + i];
      if (t < N - 1) {
        const double* Ft = &F[t * NX * NT];
        for (int j = 0; j < NX; ++j) {
          const double lj = lnext[j];
          for (int i = 0; i < NX; ++i) lt[i] += Ft[j * NT + i] * lj;
          for (int i = 0; i < NU; ++i) gut[i] += Ft[j * NT + NX + i] * lj;
        }
      }
      std::memcpy(lnext, lt, sizeof lnext);
    }
  }

  // near[t*NU+i]: where the input is: -2 at its lower bound, -1 above it by at most u_tol, +2 at its upper bound,
  // +1 below it by at most u_tol, 0 farther from both; returns whether any is at -1 or +1 (strictly inside)
  bool near_bounds(const Params& P, double u_tol, int8_t* near) const {
    bool inside = false;
    for (int t = 0; t < N; ++t)
      for (int i = 0; i < NU; ++i) {
        const double ui = u[t * NU + i];
        int8_t nb = 0;
        if (ui <= lo_at[i]) nb = -2;
        else if (ui >= hi_at[i]) nb = 2;
        else if (ui <= P.lo[i] + u_tol) nb = -1;
        else if (ui >= P.hi[i] - u_tol) nb = 1;
        near[t * NU + i] = nb;
        inside = inside || nb == -1 || nb == 1;
      }
    return inside;
  }

  // the absolute projected-gradient residual max |dJ/du| over the inputs not held (cost units per input unit;
  // needs costates())
  double residual(const uint8_t* held) const {
    double res = 0.0;
    for (int j = 0; j < N * NU; ++j)
      if (!held[j]) res = std::max(res, std::fabs(gu[j]));
    return res;
  }

  // Riccati backward pass with box-QP per stage; false if a stage Hessian is not PD. dV: expected reduction.
  // clamped (optional): clamped[t*NU+i] = the stage QP holds input i at a bound (its step ends there and the
  // QP's gradient, the local multiplier estimate, pushes it outward)
  bool backward(const Params& P, const Settings& S, double mu, double* dV, uint8_t* clamped = nullptr) {
    double V[NX * NX], v[NX];
    dV[0] = dV[1] = 0.0;
    for (int t = N - 1; t >= 0; --t) {
      double Q[NT * NT], q[NT];
      std::memcpy(Q, &C[t * NT * NT], sizeof Q);
      std::memcpy(q, &g[t * NT], sizeof q);
      // at t = 0 dx_0 = 0: only the u-block (the step k_0) is needed, no feedback gain / value function
      if (t < N - 1) add_FtVF<M>(&F[t * NX * NT], V, v, P.dt, t == 0 ? NX : 0, Q, q);
      double Huu[NU * NU], qu[NU], lo[NU], hi[NU], L[16];
      for (int i = 0; i < NU; ++i) {
        for (int j = 0; j < NU; ++j) Huu[i * NU + j] = Q[(NX + i) * NT + NX + j];
        Huu[i * NU + i] += mu;
        qu[i] = q[NX + i];
        lo[i] = P.lo[i] - u[t * NU + i];
        hi[i] = P.hi[i] - u[t * NU + i];
      }
      double* kt = &k[t * NU];
      double* Kt = &K[t * NU * NX];
      bool freev[NU];
      int fidx[NU], nf;
      if (!boxqp(Huu, qu, lo, hi, NU, S.qp_max, kt, freev, L, fidx, &nf)) return false;
      if (clamped)
        for (int i = 0; i < NU; ++i) clamped[t * NU + i] = !freev[i];
      // K_free = -Huu_ff^-1 Qux_f, clamped rows 0
      if (t > 0) gain_rows<NX, NT>(L, nf, fidx, Q, Kt);
      else std::memset(Kt, 0, sizeof(double) * NU * NX);
      double Quuk[NU];
      for (int i = 0; i < NU; ++i) {
        double s = 0.0;
        for (int j = 0; j < NU; ++j) s += Q[(NX + i) * NT + NX + j] * kt[j];
        Quuk[i] = s;
        dV[0] += kt[i] * qu[i];
        dV[1] += 0.5 * kt[i] * s;
      }
      if (t == 0) break;
      // V = Qxx + K'Quu K + K'Qux + Qux'K ;  v = qx + K'Quu k + K'qu + Qux'k. Without regularization the
      // free rows satisfy Quu_ff K_f = -Qux_f and Quu_f. k + qu_f = 0 (clamped rows of K are 0), so this is
      // V = Qxx + Qux'K, v = qx + Qux'k (a third of the flops)
      if (mu == 0.0) {
        value_rows<NX, NT>(Q, q, Kt, kt, true, V, v);
        continue;
      }
      double QuuK[NU * NX];
      for (int i = 0; i < NU; ++i)
        for (int j = 0; j < NX; ++j) {
          double s = 0.0;
          for (int l = 0; l < NU; ++l) s += Q[(NX + i) * NT + NX + l] * Kt[l * NX + j];
          QuuK[i * NX + j] = s;
        }
      for (int i = 0; i < NX; ++i) {
        for (int j = i; j < NX; ++j) {
          double s = Q[i * NT + j];
          for (int l = 0; l < NU; ++l)
            s += Kt[l * NX + i] * QuuK[l * NX + j] + Kt[l * NX + i] * Q[(NX + l) * NT + j] +
                 Q[(NX + l) * NT + i] * Kt[l * NX + j];
          V[i * NX + j] = s;
          V[j * NX + i] = s;
        }
        double s = q[i];
        for (int l = 0; l < NU; ++l) s += Kt[l * NX + i] * (Quuk[l] + qu[l]) + Q[(NX + l) * NT + i] * kt[l];
        v[i] = s;
      }
    }
    return true;
  }

  // rollout of the feedback policy with step alpha into (xt, ut); returns cost
  double forward(const Params& P, const double* x0, double alpha) {
    std::memcpy(&xt[0], x0, sizeof(double) * NX);
    double J = 0.0, rnd = 0.0;
    Jabs = 0.0;
    for (int t = 0; t < N; ++t) {
      const double* xb = &x[t * NX];
      double* xx = &xt[t * NX];
      double* uu = &ut[t * NU];
      double dx[NX];
      for (int i = 0; i < NX; ++i) dx[i] = xx[i] - xb[i];
      for (int i = 0; i < NU; ++i) {
        double s = u[t * NU + i] + alpha * k[t * NU + i];
        for (int j = 0; j < NX; ++j) s += K[(t * NU + i) * NX + j] * dx[j];
        const double cl = std::min(std::max(s, P.lo[i]), P.hi[i]);
        uu[i] = representable(cl, P.lo[i], P.hi[i]);
        rnd = std::max(rnd, std::fabs(uu[i] - cl));
      }
      J += stage_cost(t, xx, uu);
      if (t < N - 1) step<M>(P, xx, uu, xx + NX);
    }
    last_rnd = rnd;
    return J;
  }
};

template <class T>
inline void store(T* dst, const double* src, int n) {
  for (int i = 0; i < n; ++i) dst[i] = (T)src[i];
}

// ---------------------------------------------------------------------------------------- batched solve
template <class M, class T>
void solve(const double* pp, const double* sp, int N, int B, const T* x0in, const T* Cin, int dense, const T* cin,
           const T* uinit, T* uout, T* xout, uint8_t* active, int32_t* iters, double* resid, double* stepout,
           uint8_t* conv, uint8_t* failed, double* cost) {
  constexpr int NX = M::NX, NU = M::NU;
  const Params P(pp);
  const Settings S(sp);
  Problem<M> pr(N);
  pr.set_rounding(P, sizeof(T) < sizeof(double));
  std::vector<uint8_t> act(N * NU);
  double hover[NU];
  {  // hover input: allocation^-1 [m g, 0, 0, 0] for rotor, [m g, 0, 0, 0] for ctbr; from settings block
    for (int i = 0; i < NU; ++i) hover[i] = sp[10 + i];
  }
  std::vector<int8_t> near(N * NU);
  std::vector<uint8_t> clamped(N * NU);
  // backward pass from regularization mu on, raised until every stage QP is convex; false if none is by reg_max
  auto backward_reg = [&](double& mu, double* dV, uint8_t* cl) {
    while (mu <= S.reg_max) {
      if (pr.backward(P, S, mu, dV, cl)) return true;
      mu = std::max(mu * S.reg_factor, 1e-8);
    }
    return false;
  };
  // The active set at the current (linearized) iterate, into act (the inputs the gradient keeps fixed). An input
  // at a bound is held iff its multiplier, dJ/du there, pushes it outward: with the wrong sign it moves into the
  // interior at the optimum. An input strictly inside but within u_tol of a bound (an iterate that has not
  // reached the bound, or one that is free near it) is held iff the stage QP of a backward pass at the iterate
  // moves it onto the bound with the QP's gradient (the multiplier estimate there) pushing outward; where no
  // backward pass is convex, the sign of dJ/du decides for it too. tried: a backward pass was run (returned: it
  // succeeded; its gains are then the next step's).
  auto hold_set = [&](double& mu, double* dV, bool& tried) {
    pr.costates();
    tried = pr.near_bounds(P, S.u_tol, &near[0]);
    const bool bw = tried && backward_reg(mu, dV, &clamped[0]);
    for (int j = 0; j < N * NU; ++j) {
      const int8_t nb = near[j];
      const bool outward = nb < 0 ? pr.gu[j] > 0.0 : pr.gu[j] < 0.0;
      act[j] = nb != 0 && ((nb == -1 || nb == 1) && bw ? clamped[j] != 0 : outward);
    }
    return bw;
  };
  for (int b = 0; b < B; ++b) {
    double x0[NX];
    bool ok_in = all_finite(x0in + (long)b * NX, NX);
    for (int i = 0; i < NX; ++i) x0[i] = std::isfinite((double)x0in[(long)b * NX + i]) ? (double)x0in[(long)b * NX + i] : 0.0;
    if (!ok_in) {  // sanitized start: finite entries kept, a broken attitude reset to level
      x0[3] = 1.0; x0[4] = x0[5] = x0[6] = 0.0;
    }
    ok_in = pr.load_cost(Cin, dense, cin, B, b) && ok_in;
    // initial guess: warm start if finite (clamped), else hover; rnd: max |rounding| of the current iterate
    double rnd = 0.0;
    auto start_at = [&](int t, int i, double v) {
      const double cl = std::min(std::max(v, P.lo[i]), P.hi[i]);
      pr.u[t * NU + i] = pr.representable(cl, P.lo[i], P.hi[i]);
      rnd = std::max(rnd, std::fabs(pr.u[t * NU + i] - cl));
    };
    for (int t = 0; t < N; ++t)
      for (int i = 0; i < NU; ++i) {
        const double v = uinit ? (double)uinit[((long)t * B + b) * NU + i] : hover[i];
        start_at(t, i, std::isfinite(v) ? v : hover[i]);
      }
    int it = 0;
    double res = INFINITY, J = INFINITY, dist = INFINITY;  // dist: max |du| of the last full Newton step
    bool fail = !ok_in, converged = false;
    std::fill(act.begin(), act.end(), 0);
    if (!fail) {
      J = pr.rollout(P, x0, &pr.u[0], &pr.x[0]);
      if (!std::isfinite(J) || !all_finite(&pr.x[0], N * NX)) {
        rnd = 0.0;
        for (int t = 0; t < N; ++t)  // warm start diverged: hover
          for (int i = 0; i < NU; ++i) start_at(t, i, hover[i]);
        J = pr.rollout(P, x0, &pr.u[0], &pr.x[0]);
        if (!std::isfinite(J) || !all_finite(&pr.x[0], N * NX)) fail = true;
      }
    }
    if (!fail) {
      double mu = S.reg_init;
      std::fill(pr.k.begin(), pr.k.end(), 0.0);
      bool small_step = false;
      for (;;) {
        pr.linearize(P);
        double dV[2];
        bool tried = false;
        bool bw = hold_set(mu, dV, tried);
        res = pr.residual(&act[0]);
        if (!std::isfinite(res)) { fail = it == 0; break; }
        // converged: stationary (absolute projected gradient), or the last step was a full (alpha = 1) Newton
        // step no input of which moved more than u_tol (input units): the distance estimate to the optimum
        if (res <= S.tol) { converged = true; dist = 0.0; break; }
        if (dist + rnd <= S.u_tol) { converged = true; break; }
        if (it >= S.max_iter || small_step) break;
        // backward pass (hold_set's where it ran one), increasing the regularization until every stage QP is convex
        if (!tried) bw = backward_reg(mu, dV, nullptr);
        if (!bw) break;
        // line search: alpha = 1, decay, ... until the cost decreases
        double alpha = 1.0, Jn = INFINITY;
        bool acc = false, full = false;
        for (int ls = 0; ls < S.ls_max; ++ls) {
          Jn = pr.forward(P, x0, alpha);
          // a decrease, or (full step only) a change within the cost's rounding level: near the optimum the
          // decrease ~ residual^2 drops below it and would otherwise stall the Newton-like steps
          const bool dec = Jn < J || (ls == 0 && Jn - J <= 1e-13 * pr.Jabs);
          if (dec && all_finite(&pr.xt[0], N * NX)) { acc = true; full = ls == 0; break; }
          alpha *= S.ls_decay;
        }
        ++it;
        if (!acc) {  // no decrease: more regularization (shorter, more gradient-like steps) next time
          dist = INFINITY;
          mu = std::max(mu * S.reg_factor, 1e-6);
          if (mu > S.reg_max) break;
          continue;
        }
        double du2 = 0.0, dmax = 0.0;
        for (int i = 0; i < N * NU; ++i) {
          const double d = pr.ut[i] - pr.u[i];
          du2 += d * d;
          dmax = std::max(dmax, std::fabs(d));
        }
        // a damped step (alpha < 1) or a regularized one says nothing about the distance left
        dist = full && mu <= std::max(S.reg_init, 1e-6) ? dmax : INFINITY;
        pr.x.swap(pr.xt);
        pr.u.swap(pr.ut);
        rnd = pr.last_rnd;
        J = Jn;
        mu = mu / S.reg_factor < 1e-8 ? S.reg_init : std::max(S.reg_init, mu / S.reg_factor);
        if (std::sqrt(du2) < S.step_tol) small_step = true;
      }
    }
    if (fail) {
      // fallback: the (finite, clamped) initial guess rolled out from the sanitized start; zero gradients
      for (int t = 0; t < N; ++t)
        for (int i = 0; i < NU; ++i) {
          double v = uinit ? (double)uinit[((long)t * B + b) * NU + i] : hover[i];
          if (!std::isfinite(v)) v = hover[i];
          pr.u[t * NU + i] = std::min(std::max(v, P.lo[i]), P.hi[i]);
        }
      pr.rollout(P, x0, &pr.u[0], &pr.x[0]);
      if (!all_finite(&pr.x[0], N * NX))
        for (int t = 0; t < N; ++t) std::memcpy(&pr.x[t * NX], x0, sizeof x0);
      converged = false;
      std::fill(act.begin(), act.end(), 0);
      J = NAN;
      dist = INFINITY;
    }
    // in float32 the iterate is the returned tensor (round32): the residual, active set and cost are its own;
    // the rounding of its inputs adds to the distance estimate (step)
    for (int t = 0; t < N; ++t) {
      store(uout + ((long)t * B + b) * NU, &pr.u[t * NU], NU);
      store(xout + ((long)t * B + b) * NX, &pr.x[t * NX], NX);
      for (int i = 0; i < NU; ++i) active[((long)t * B + b) * NU + i] = act[t * NU + i];
    }
    iters[b] = it;
    resid[b] = fail ? INFINITY : res;
    stepout[b] = dist + rnd;  // inf for failed
    conv[b] = converged;
    failed[b] = fail;
    cost[b] = J;
  }
}

// ---------------------------------------------------------------------------------------- implicit backward
// Solves the LQR of the KKT system linearized at the solution (active inputs fixed) with linear term
// (gx, gu) = dL/d(x, u), and returns its trajectory dtau (N,B,NT) and the value gradient at t=0 (dx0 = dL/dx_init).
// flags[b]: 0 ok, 1 exact Hessian not positive definite on the free set -> Gauss-Newton used, 2 skipped/failed.
template <class M, class T>
void backward(const double* pp, int N, int B, const T* xin, const T* uin, const T* Cin, int dense, const T* cin,
              const uint8_t* active, const uint8_t* skip, const T* gx, const T* gu, int exact, T* dtau, T* dx0,
              uint8_t* flags) {
  constexpr int NX = M::NX, NU = M::NU, NT = M::NT;
  const Params P(pp);
  Problem<M> pr(N);
  std::vector<double> H(N * NT * NT), lin(N * NT), Ks(N * NU * NX), ks(N * NU);
  std::vector<Stages<M>> stages(exact ? N : 0);
  for (int b = 0; b < B; ++b) {
    if (skip[b]) {
      for (int t = 0; t < N; ++t)
        for (int i = 0; i < NT; ++i) dtau[((long)t * B + b) * NT + i] = 0;
      for (int i = 0; i < NX; ++i) dx0[(long)b * NX + i] = 0;
      flags[b] = 2;
      continue;
    }
    pr.load_cost(Cin, dense, cin, B, b);
    for (int t = 0; t < N; ++t) {
      for (int i = 0; i < NX; ++i) pr.x[t * NX + i] = (double)xin[((long)t * B + b) * NX + i];
      for (int i = 0; i < NU; ++i) pr.u[t * NU + i] = (double)uin[((long)t * B + b) * NU + i];
      for (int i = 0; i < NX; ++i) lin[t * NT + i] = gx ? (double)gx[((long)t * B + b) * NX + i] : 0.0;
      for (int i = 0; i < NU; ++i) lin[t * NT + NX + i] = gu ? (double)gu[((long)t * B + b) * NU + i] : 0.0;
    }
    pr.linearize(P, exact ? &stages[0] : nullptr);
    pr.costates();  // costates lam_t
    int flag = 0;
    for (int attempt = 0; attempt < 2; ++attempt) {
      const bool use_exact = exact && attempt == 0;
      for (int t = 0; t < N; ++t) {
        std::memcpy(&H[t * NT * NT], &pr.C[t * NT * NT], sizeof(double) * NT * NT);
        if (use_exact && t < N - 1) hess_from_stages<M>(P, stages[t], &pr.u[t * NU], &pr.lam[(t + 1) * NX], &H[t * NT * NT]);
      }
      double V[NX * NX], v[NX];
      bool ok = true;
      for (int t = N - 1; t >= 0 && ok; --t) {
        double Q[NT * NT], q[NT];
        std::memcpy(Q, &H[t * NT * NT], sizeof Q);
        std::memcpy(q, &lin[t * NT], sizeof q);
        if (t < N - 1) add_FtVF<M>(&pr.F[t * NX * NT], V, v, P.dt, 0, Q, q);
        int fidx[NU], nf = 0;
        for (int i = 0; i < NU; ++i)
          if (!active[((long)t * B + b) * NU + i]) fidx[nf++] = i;
        double L[16];
        for (int a = 0; a < nf; ++a)
          for (int c2 = 0; c2 < nf; ++c2) L[a * 4 + c2] = Q[(NX + fidx[a]) * NT + NX + fidx[c2]];
        if (!chol(L, nf, 4)) { ok = false; break; }
        double* kt = &ks[t * NU];
        double* Kt = &Ks[t * NU * NX];
        std::memset(kt, 0, sizeof(double) * NU);
        {
          double col[NU];
          for (int a = 0; a < nf; ++a) col[a] = -q[NX + fidx[a]];
          chol_solve(L, nf, 4, col);
          for (int a = 0; a < nf; ++a) kt[fidx[a]] = col[a];
        }
        if (t > 0) gain_rows<NX, NT>(L, nf, fidx, Q, Kt);
        else std::memset(Kt, 0, sizeof(double) * NU * NX);  // K_0 multiplies dx_0 = 0: not needed
        // V = Qxx + Qux'K, v = qx + Qux'k (exact: Quu_ff K_f = -Qux_f, Quu_f. k = -q_u,f); v_0 = dL/dx_init
        value_rows<NX, NT>(Q, q, Kt, kt, t > 0, V, v);
      }
      if (!ok) {
        if (use_exact) { flag = 1; continue; }
        flag = 2;
        break;
      }
      // forward: dx_0 = 0, du = k + K dx, dx+ = F [dx; du]
      double dx[NX] = {0};
      for (int t = 0; t < N; ++t) {
        double du[NU];
        for (int i = 0; i < NU; ++i) {
          double s = ks[t * NU + i];
          for (int j = 0; j < NX; ++j) s += Ks[(t * NU + i) * NX + j] * dx[j];
          du[i] = s;
        }
        T* out = dtau + ((long)t * B + b) * NT;
        for (int i = 0; i < NX; ++i) out[i] = (T)dx[i];
        for (int i = 0; i < NU; ++i) out[NX + i] = (T)du[i];
        if (t < N - 1) {
          const double* Ft = &pr.F[t * NX * NT];
          double nx_[NX];
          for (int i = 0; i < NX; ++i) {
            double s = 0.0;
            for (int j = 0; j < NX; ++j) s += Ft[i * NT + j] * dx[j];
            for (int j = 0; j < NU; ++j) s += Ft[i * NT + NX + j] * du[j];
            nx_[i] = s;
          }
          std::memcpy(dx, nx_, sizeof dx);
        }
      }
      store(dx0 + (long)b * NX, v, NX);
      break;
    }
    if (flag == 2) {
      for (int t = 0; t < N; ++t)
        for (int i = 0; i < NT; ++i) dtau[((long)t * B + b) * NT + i] = 0;
      for (int i = 0; i < NX; ++i) dx0[(long)b * NX + i] = 0;
    }
    flags[b] = (uint8_t)flag;
  }
}

template <class M>
void dyn(const double* pp, int B, const double* x, const double* u, const double* lam, double* xn, double* F,
         double* H) {
  constexpr int NX = M::NX, NU = M::NU, NT = M::NT;
  const Params P(pp);
  for (int b = 0; b < B; ++b) {
    step_jac<M>(P, x + (long)b * NX, u + (long)b * NU, xn + (long)b * NX, F + (long)b * NX * NT);
    if (lam && H) {
      double* Hb = H + (long)b * NT * NT;
      std::memset(Hb, 0, sizeof(double) * NT * NT);
      step_hess<M>(P, x + (long)b * NX, u + (long)b * NU, lam + (long)b * NX, Hb);
    }
  }
}

}  // namespace

// ---------------------------------------------------------------------------------------- Python module
// acmpc._diffmpc, built at install time by setup.py (pybind11). Every array argument is typed: its dtype must
// match exactly (noconvert: no silent conversion copies), it must be C-contiguous, and its shape is checked
// against (N, B, nx, nu) of the model before any pointer is used. Outputs are new numpy arrays allocated here
// (cheaper than allocating tensors in Python; torch.from_numpy wraps them without a copy). The GIL is released
// while the core runs.

namespace {

enum class Model : int { Rotor = 0, Ctbr = 1, CtbrLoop = 2, CtbrLag = 3 };  // acmpc.dynamics.MODELS lists the names in this order

template <class T>
using Arr = py::array_t<T, py::array::c_style>;

[[noreturn]] void shape_error(const char* name, const py::array& a, const std::vector<py::ssize_t>& want) {
  std::string got = "(", need = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) got += std::to_string(a.shape(i)) + (i + 1 < a.ndim() ? ", " : "");
  for (size_t i = 0; i < want.size(); ++i) need += std::to_string(want[i]) + (i + 1 < want.size() ? ", " : "");
  throw py::value_error(std::string(name) + ": shape " + got + ") where " + need + ") is needed");
}

void need_shape(const char* name, const py::array& a, const std::vector<py::ssize_t>& want) {
  if (a.ndim() != (py::ssize_t)want.size()) shape_error(name, a, want);
  for (size_t i = 0; i < want.size(); ++i)
    if (a.shape(i) != want[i]) shape_error(name, a, want);
}

struct Sizes {
  py::ssize_t nx, nu;
};

Sizes sizes(Model m) {
  switch (m) {
    case Model::Rotor: return {Rotor::NX, Rotor::NU};
    case Model::Ctbr: return {Ctbr::NX, Ctbr::NU};
    case Model::CtbrLoop: return {CtbrLoop::NX, CtbrLoop::NU};
    case Model::CtbrLag: return {CtbrLag::NX, CtbrLag::NU};
  }
  throw py::value_error("unknown model id " + std::to_string((int)m));
}

// (N, B) from c (N, B, nt); C is (N, B, nt) diagonal or (N, B, nt, nt) dense: returns the dense flag
int cost_layout(const py::array& C, const py::array& c, py::ssize_t& N, py::ssize_t& B, py::ssize_t nt) {
  if (c.ndim() != 3) throw py::value_error("c: (N, B, nt) is needed, got " + std::to_string(c.ndim()) + " dims");
  N = c.shape(0), B = c.shape(1);
  need_shape("c", c, {N, B, nt});
  if (C.ndim() == 3) return need_shape("C", C, {N, B, nt}), 0;
  need_shape("C", C, {N, B, nt, nt});
  return 1;
}

template <class T>
py::tuple py_solve(Model model, const Arr<double>& pp, const Arr<double>& sp, const Arr<T>& x0, const Arr<T>& C,
                   const Arr<T>& c, const std::optional<Arr<T>>& uinit) {
  const auto [nx, nu] = sizes(model);
  need_shape("params", pp, {36});
  need_shape("settings", sp, {16});
  py::ssize_t N, B;
  const int dense = cost_layout(C, c, N, B, nx + nu);
  need_shape("x0", x0, {B, nx});
  if (uinit) need_shape("u_init", *uinit, {N, B, nu});
  Arr<T> u({N, B, nu}), x({N, B, nx});
  Arr<bool> active({N, B, nu}), conv({B}), failed({B});
  Arr<int32_t> iters({B});
  Arr<double> resid({B}), step({B}), cost({B});
  const T* ui = uinit ? uinit->data() : nullptr;
  T *uo = u.mutable_data(), *xo = x.mutable_data();
  auto* ao = reinterpret_cast<uint8_t*>(active.mutable_data());
  auto* co = reinterpret_cast<uint8_t*>(conv.mutable_data());
  auto* fo = reinterpret_cast<uint8_t*>(failed.mutable_data());
  int32_t* io = iters.mutable_data();
  double *ro = resid.mutable_data(), *so = step.mutable_data(), *ko = cost.mutable_data();
  {
    py::gil_scoped_release nogil;
    const int n = (int)N, b = (int)B;
    if (model == Model::Rotor)
      solve<Rotor, T>(pp.data(), sp.data(), n, b, x0.data(), C.data(), dense, c.data(), ui, uo, xo, ao, io, ro, so,
                      co, fo, ko);
    else if (model == Model::Ctbr)
      solve<Ctbr, T>(pp.data(), sp.data(), n, b, x0.data(), C.data(), dense, c.data(), ui, uo, xo, ao, io, ro, so,
                     co, fo, ko);
    else if (model == Model::CtbrLoop)
      solve<CtbrLoop, T>(pp.data(), sp.data(), n, b, x0.data(), C.data(), dense, c.data(), ui, uo, xo, ao, io, ro,
                         so, co, fo, ko);
    else
      solve<CtbrLag, T>(pp.data(), sp.data(), n, b, x0.data(), C.data(), dense, c.data(), ui, uo, xo, ao, io, ro,
                        so, co, fo, ko);
  }
  return py::make_tuple(u, x, conv, failed, iters, resid, cost, active, step);
}

template <class T>
py::tuple py_backward(Model model, const Arr<double>& pp, const Arr<T>& x, const Arr<T>& u, const Arr<T>& C,
                      const Arr<T>& c, const Arr<bool>& active, const Arr<bool>& skip,
                      const std::optional<Arr<T>>& gx, const std::optional<Arr<T>>& gu, bool exact) {
  const auto [nx, nu] = sizes(model);
  need_shape("params", pp, {36});
  py::ssize_t N, B;
  const int dense = cost_layout(C, c, N, B, nx + nu);
  need_shape("x", x, {N, B, nx});
  need_shape("u", u, {N, B, nu});
  need_shape("active", active, {N, B, nu});
  need_shape("skip", skip, {B});
  if (gx) need_shape("grad_x", *gx, {N, B, nx});
  if (gu) need_shape("grad_u", *gu, {N, B, nu});
  Arr<T> dtau({N, B, nx + nu}), dx0({B, nx});
  Arr<uint8_t> flags({B});
  const auto* ac = reinterpret_cast<const uint8_t*>(active.data());
  const auto* sk = reinterpret_cast<const uint8_t*>(skip.data());
  const T* gxp = gx ? gx->data() : nullptr;
  const T* gup = gu ? gu->data() : nullptr;
  T *dt = dtau.mutable_data(), *dx = dx0.mutable_data();
  uint8_t* fl = flags.mutable_data();
  {
    py::gil_scoped_release nogil;
    const int n = (int)N, b = (int)B, ex = exact ? 1 : 0;
    if (model == Model::Rotor)
      backward<Rotor, T>(pp.data(), n, b, x.data(), u.data(), C.data(), dense, c.data(), ac, sk, gxp, gup, ex, dt,
                         dx, fl);
    else if (model == Model::Ctbr)
      backward<Ctbr, T>(pp.data(), n, b, x.data(), u.data(), C.data(), dense, c.data(), ac, sk, gxp, gup, ex, dt, dx,
                        fl);
    else if (model == Model::CtbrLoop)
      backward<CtbrLoop, T>(pp.data(), n, b, x.data(), u.data(), C.data(), dense, c.data(), ac, sk, gxp, gup, ex, dt,
                            dx, fl);
    else
      backward<CtbrLag, T>(pp.data(), n, b, x.data(), u.data(), C.data(), dense, c.data(), ac, sk, gxp, gup, ex, dt,
                           dx, fl);
  }
  return py::make_tuple(dtau, dx0, flags);
}

py::tuple py_dynamics(Model model, const Arr<double>& pp, const Arr<double>& x, const Arr<double>& u,
                      const std::optional<Arr<double>>& lam) {
  const auto [nx, nu] = sizes(model);
  need_shape("params", pp, {36});
  if (x.ndim() != 2) throw py::value_error("x: (B, nx) is needed");
  const py::ssize_t B = x.shape(0), nt = nx + nu;
  need_shape("x", x, {B, nx});
  need_shape("u", u, {B, nu});
  if (lam) need_shape("lam", *lam, {B, nx});
  Arr<double> xn({B, nx}), F({B, nx, nt});
  py::object H = py::none();
  double* Ho = nullptr;
  if (lam) {
    Arr<double> h({B, nt, nt});
    Ho = h.mutable_data();
    H = h;
  }
  double *xo = xn.mutable_data(), *Fo = F.mutable_data();
  const double* lp = lam ? lam->data() : nullptr;
  {
    py::gil_scoped_release nogil;
    if (model == Model::Rotor)
      dyn<Rotor>(pp.data(), (int)B, x.data(), u.data(), lp, xo, Fo, Ho);
    else if (model == Model::Ctbr)
      dyn<Ctbr>(pp.data(), (int)B, x.data(), u.data(), lp, xo, Fo, Ho);
    else if (model == Model::CtbrLoop)
      dyn<CtbrLoop>(pp.data(), (int)B, x.data(), u.data(), lp, xo, Fo, Ho);
    else
      dyn<CtbrLag>(pp.data(), (int)B, x.data(), u.data(), lp, xo, Fo, Ho);
  }
  return py::make_tuple(xn, F, H);
}

#ifndef QUADRACE_SOURCE_SHA
#define QUADRACE_SOURCE_SHA "unknown"
#endif

}  // namespace

PYBIND11_MODULE(_diffmpc, m) {
  using namespace pybind11::literals;
  m.doc() = "quadrace's batched box-constrained iLQR and its implicit-differentiation backward (C++ core)";
  m.attr("ABI_VERSION") = 8;
  m.attr("SOURCE_SHA") = QUADRACE_SOURCE_SHA;  // sha256 of this file at build time (stale-build check)
  py::enum_<Model>(m, "Model").value("rotor", Model::Rotor).value("ctbr", Model::Ctbr)
      .value("ctbr_loop", Model::CtbrLoop).value("ctbr_lag", Model::CtbrLag);
  m.def(
      "model_sizes", [](Model mdl) { auto s = sizes(mdl); return py::make_tuple(s.nx, s.nu); }, "model"_a,
      "(nx, nu) of a model");
#define SOLVE_ARGS_PY                                                                                   \
  "model"_a, "params"_a.noconvert(), "settings"_a.noconvert(), "x0"_a.noconvert(), "C"_a.noconvert(), \
      "c"_a.noconvert(), "u_init"_a.noconvert().none(true)
#define SOLVE_DOC \
  "iLQR solve -> (u (N,B,nu), x (N,B,nx), converged (B,), failed (B,), iters (B,) int32, residual (B,), " \
  "cost (B,), active (N,B,nu), step (B,))"
#define BACK_ARGS_PY                                                                                            \
  "model"_a, "params"_a.noconvert(), "x"_a.noconvert(), "u"_a.noconvert(), "C"_a.noconvert(), "c"_a.noconvert(), \
      "active"_a.noconvert(), "skip"_a.noconvert(), "grad_x"_a.noconvert().none(true),                          \
      "grad_u"_a.noconvert().none(true), "exact"_a
#define BACK_DOC "adjoint LQR at the solution -> (dtau (N,B,nt), dx0 (B,nx), flags (B,) uint8 0 ok/1 GN/2 zeroed)"
  m.def("solve_f64", &py_solve<double>, SOLVE_ARGS_PY, SOLVE_DOC);
  m.def("solve_f32", &py_solve<float>, SOLVE_ARGS_PY, SOLVE_DOC);
  m.def("backward_f64", &py_backward<double>, BACK_ARGS_PY, BACK_DOC);
  m.def("backward_f32", &py_backward<float>, BACK_ARGS_PY, BACK_DOC);
  m.def("dynamics", &py_dynamics, "model"_a, "params"_a.noconvert(), "x"_a.noconvert(), "u"_a.noconvert(),
        "lam"_a.noconvert().none(true),
        "one RK4/Euler step -> (x_next (B,nx), F = [A B] (B,nx,nt), H = Hessian of lam' f (B,nt,nt) or None)");
}
