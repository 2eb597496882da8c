// The exponential step of retinatorch.photocurrent.solvers._advance as a plain C++ loop, for CPU inference.
//
// Built at first use by retinatorch/photocurrent/native.py (any C++17 compiler; no torch headers) and called
// through ctypes on the tensors' memory. The update per cone and step is the same as _advance (see its
// docstring and the module docstring of solvers.py for the equations); what differs is only how the work is
// laid out: each call advances a block of BLOCK cones through all time steps with the state held in L1-sized
// arrays (start and end of the step, swapped each step), so every intermediate stays in registers or L1 (the torch.compile'd chunk stores and reloads about
// fifteen full-length intermediates per 8 steps). The inner loop over cones is branch-free and vectorised by
// the compiler; exp is computed by a Cody-Waite reduction and a Taylor polynomial of degree 13 (double,
// < 2 ulp on the range used) or 7 (float, < 2 ulp), since libm's exp does not vectorise without -ffast-math.
//
// One substep per input step (other substep counts run on the torch path). Where a cone's PDE activity changes
// by more than max_change (relative) within a step, that cone's step is redone from its start with
// m = min(max_substeps, ceil(change / max_change)) substeps: the torch path's rule, but decided per cone, so a
// cone's result never depends on the other cones (the torch path redoes the step for all cones with the
// largest m).
//
// HILL_H and HILL_N (the integer Hill exponents h and n) are set by -D at build time.
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#ifndef HILL_H
#error "define HILL_H"
#endif
#ifndef HILL_N
#error "define HILL_N"
#endif

namespace {

constexpr int64_t BLOCK = 256;  // cones per block: 2 x 6 state arrays of 256 doubles = 24 KiB (L1 is 32 KiB)
constexpr int NCONST = 20;      // the layout of solvers._CONSTANTS

template <typename T, int E>
inline T ipow(T x) {
  if constexpr (E == 1) {
    return x;
  } else if constexpr (E % 2 == 0) {
    T y = ipow<T, E / 2>(x);
    return y * y;
  } else {
    return x * ipow<T, E - 1>(x);
  }
}

// The constants of exp for one type: the largest argument with a normal result, the round-to-nearest
// shifter 1.5·2^(mantissa bits), ln 2 split in a part exact in n·ln2_hi and the rest, the mantissa width, the
// exponent bias.
template <typename T>
struct ExpTraits;
template <>
struct ExpTraits<double> {
  using U = uint64_t;
  static constexpr double limit = 708.0, shifter = 0x1.8p52, log2e = 1.4426950408889634;
  static constexpr double ln2_hi = 0x1.62e42fefa3800p-1, ln2_lo = 0x1.ef35793c76730p-45;
  static constexpr int mantissa = 52, bias = 1023;
  // e^r = sum r^i / i!, i = 0..13 (|r| <= ln2/2: error < 2e-16), by Estrin's scheme (short dependency chains)
  static double poly(double r) {
    const double r2 = r * r, r4 = r2 * r2, r8 = r4 * r4;
    const double e03 = (1.0 + r) + r2 * (0.5 + r * (1.0 / 6.0));
    const double e47 = (1.0 / 24.0 + r * (1.0 / 120.0)) + r2 * (1.0 / 720.0 + r * (1.0 / 5040.0));
    const double e811 = (1.0 / 40320.0 + r * (1.0 / 362880.0)) + r2 * (1.0 / 3628800.0 + r * (1.0 / 39916800.0));
    const double e1213 = 1.0 / 479001600.0 + r * (1.0 / 6227020800.0);
    return (e03 + r4 * e47) + r8 * (e811 + r4 * e1213);
  }
};
template <>
struct ExpTraits<float> {
  using U = uint32_t;
  static constexpr float limit = 87.0f, shifter = 0x1.8p23f, log2e = 1.44269504f;
  static constexpr float ln2_hi = 0.693145751953125f, ln2_lo = 1.428606765330187e-06f;
  static constexpr int mantissa = 23, bias = 127;
  // i = 0..7 (error < 6e-9)
  static float poly(float r) {
    const float r2 = r * r, r4 = r2 * r2;
    const float e03 = (1.0f + r) + r2 * (0.5f + r * (1.0f / 6.0f));
    const float e47 = (1.0f / 24.0f + r * (1.0f / 120.0f)) + r2 * (1.0f / 720.0f + r * (1.0f / 5040.0f));
    return e03 + r4 * e47;
  }
};

// exp(-z) for z >= 0 (NaN propagates). Range reduction -z = n ln2 + r with the shifter trick (t's low
// mantissa bits hold n), e^r by the polynomial, 2^n built in the exponent bits; arguments whose result is
// below the smallest normal number return 0 (the true value is < 1e-307 in double, < 2e-38 in float).
template <typename T>
inline T exp_neg(T z) {
  using E = ExpTraits<T>;
  using U = typename E::U;
  const T x = z > E::limit ? -E::limit : -z;
  const T t = x * E::log2e + E::shifter;
  const T n = t - E::shifter;
  const T r = (x - n * E::ln2_hi) - n * E::ln2_lo;
  U tb;
  std::memcpy(&tb, &t, sizeof tb);
  const U sb = (tb << E::mantissa) + (U(E::bias) << E::mantissa);
  T scale;
  std::memcpy(&scale, &sb, sizeof scale);
  const T y = E::poly(r) * scale;
  return z > E::limit ? T(0) : y;
}

template <typename T>
struct Consts {
  T r_es, r_x, p_ef, p_r, p_x, p_0, i_p, i_r, i_x, i_0, s_max_h, inv_kgc, inv_cd, ca_e_h, ca_u_h, ca_e, ca_u, cs_e,
      cs_1me, k;
  explicit Consts(const double* c)
      : r_es(T(c[0])), r_x(T(c[1])), p_ef(T(c[2])), p_r(T(c[3])), p_x(T(c[4])), p_0(T(c[5])), i_p(T(c[6])),
        i_r(T(c[7])), i_x(T(c[8])), i_0(T(c[9])), s_max_h(T(c[10])), inv_kgc(T(c[11])), inv_cd(T(c[12])),
        ca_e_h(T(c[13])), ca_u_h(T(c[14])), ca_e(T(c[15])), ca_u(T(c[16])), cs_e(T(c[17])), cs_1me(T(c[18])),
        k(T(c[19])) {}
};

// One step of _advance for one cone: state (r, p, ca, cs, g, u) at the start, x the rate over the step.
template <typename T>
inline void advance(const Consts<T>& c, T x, T r, T p, T ca, T cs, T g, T u, T& r1, T& p1, T& ca1, T& cs1, T& g1,
                    T& u1) {
  const T int_p = x * c.i_x + c.i_0 + p * c.i_p + r * c.i_r;
  const T decay = exp_neg<T>(int_p);
  // g1 = g e^{-z} + s_max h (1 - e^{-z}) / (z (1 + (C/k_Gc)^n)) with one division; below z = 1e-4 the
  // quotient (1 - e^{-z})/z is 1 - z/2 (as the torch path). Both sides are computed (branch-free: vectorises).
  const T num = int_p < T(1e-4) ? T(1) - T(0.5) * int_p : T(1) - decay;
  const T zden = int_p < T(1e-4) ? T(1) : int_p;
  const T ca_half = ca * c.ca_e_h + u * c.ca_u_h;
  g1 = g * decay + c.s_max_h * num / (zden * (T(1) + ipow<T, HILL_N>(ca_half * c.inv_kgc)));
  cs1 = cs * c.cs_e + ca_half * c.cs_1me;
  u1 = ipow<T, HILL_H>(g1) / (T(1) + cs1 * c.inv_cd);
  ca1 = ca * c.ca_e + (u + u1) * c.ca_u;
  r1 = r * c.r_es + x * c.r_x;
  p1 = x * c.p_x + c.p_0 + p * c.p_ef + r * c.p_r;
}

// Advances cones [c_begin, c_end) through steps 0 .. n_steps-1 of rate (row stride rate_stride), writing the
// current after step k to out[(k + 1) * out_stride + cone]. state is (6, state_stride): r, p, ca, cs, g, u,
// updated in place to the final state. consts holds NCONST values for each substep count m = 1 .. max_m at
// consts + (m - 1) * NCONST (m = 1: the plain step). max_change <= 0 disables the PDE-change check.
// Returns the number of rates read that are negative, NaN or infinite (the step carries them forward).
template <typename T>
int64_t integrate(int64_t c_begin, int64_t c_end, int64_t n_steps, const T* rate, int64_t rate_stride, T* out,
                  int64_t out_stride, T* state, int64_t state_stride, const double* consts, int64_t max_m,
                  double max_change) {
  alignas(64) T a[6][BLOCK];
  alignas(64) T b[6][BLOCK];
  alignas(64) T w[6][BLOCK];  // the cones redone with one substep count, gathered
  alignas(64) T gx[BLOCK];
  int64_t redo_cone[BLOCK], redo_m[BLOCK], group[BLOCK];
  const Consts<T> c1(consts);
  const T neg_k = -c1.k;
  const T mc1 = max_change > 0 ? T(1) + T(max_change) : std::numeric_limits<T>::infinity();
  const T max_rate = std::numeric_limits<T>::max();
  int64_t invalid = 0;
  for (int64_t c0 = c_begin; c0 < c_end; c0 += BLOCK) {
    const int64_t nb = (c_end - c0) < BLOCK ? (c_end - c0) : BLOCK;
    for (int s = 0; s < 6; ++s) std::memcpy(a[s], state + s * state_stride + c0, nb * sizeof(T));
    T (*cur)[BLOCK] = a;  // the state at the step's start
    T (*nxt)[BLOCK] = b;  // ... and at its end
    for (int64_t k = 0; k < n_steps; ++k) {
      const T* __restrict__ xs = rate + k * rate_stride + c0;
      T* __restrict__ o = out + (k + 1) * out_stride + c0;
      const T* __restrict__ r0 = cur[0];
      const T* __restrict__ p0 = cur[1];
      const T* __restrict__ ca0 = cur[2];
      const T* __restrict__ cs0 = cur[3];
      const T* __restrict__ g0 = cur[4];
      const T* __restrict__ u0 = cur[5];
      T* __restrict__ r1 = nxt[0];
      T* __restrict__ p1 = nxt[1];
      T* __restrict__ ca1 = nxt[2];
      T* __restrict__ cs1 = nxt[3];
      T* __restrict__ g1 = nxt[4];
      T* __restrict__ u1 = nxt[5];
      int64_t flagged = 0;
      for (int64_t j = 0; j < nb; ++j) {
        const T pold = p0[j];
        T rn, pn, can, csn, gn, un;
        advance<T>(c1, xs[j], r0[j], pold, ca0[j], cs0[j], g0[j], u0[j], rn, pn, can, csn, gn, un);
        r1[j] = rn, p1[j] = pn, ca1[j] = can, cs1[j] = csn, g1[j] = gn, u1[j] = un;
        // the torch path's test |dP| > max_change min(P_new, P), division-free: one of P_new - (1 + mc) P
        // and P - (1 + mc) P_new is positive exactly when it holds (never with the check off: mc1 = inf)
        const T e1 = pn - mc1 * pold, e2 = pold - mc1 * pn;
        flagged += (e1 > e2 ? e1 : e2) > T(0) ? 1 : 0;
        o[j] = neg_k * un;
      }
      // rates that are negative, NaN or infinite (the caller then raises; the loop above is branch-free)
      for (int64_t j = 0; j < nb; ++j) invalid += (xs[j] >= T(0) && xs[j] <= max_rate) ? 0 : 1;
      if (flagged) {
        // some cones changed P too fast within the step (onsets of bright steps): redo those cones' step
        // with m substeps each, the cones of one m gathered into contiguous arrays (a vectorised loop)
        int64_t n_redo = 0;
        for (int64_t j = 0; j < nb; ++j) {
          const T pn = nxt[1][j], pold = cur[1][j];
          if (!(pn - mc1 * pold > T(0) || pold - mc1 * pn > T(0))) continue;
          const T lo = pn < pold ? pn : pold;
          const double change = double(pn > pold ? pn - pold : pold - pn) / double(lo);
          const double want = std::ceil(change / max_change);
          const int64_t m = (want == want && want < double(max_m)) ? int64_t(want) : max_m;
          if (m <= 1) continue;
          redo_cone[n_redo] = j;
          redo_m[n_redo] = m;
          ++n_redo;
        }
        for (int64_t m = 2; m <= max_m && n_redo > 0; ++m) {
          int64_t cnt = 0;
          for (int64_t i = 0; i < n_redo; ++i) {
            if (redo_m[i] != m) continue;
            const int64_t j = redo_cone[i];
            group[cnt] = j;
            gx[cnt] = xs[j];
            for (int s = 0; s < 6; ++s) w[s][cnt] = cur[s][j];
            ++cnt;
          }
          if (cnt == 0) continue;
          const Consts<T> cm(consts + (m - 1) * NCONST);
          for (int64_t sub = 0; sub < m; ++sub) {
            for (int64_t i = 0; i < cnt; ++i) {
              advance<T>(cm, gx[i], w[0][i], w[1][i], w[2][i], w[3][i], w[4][i], w[5][i], w[0][i], w[1][i],
                         w[2][i], w[3][i], w[4][i], w[5][i]);
            }
          }
          for (int64_t i = 0; i < cnt; ++i) {
            const int64_t j = group[i];
            for (int s = 0; s < 6; ++s) nxt[s][j] = w[s][i];
            o[j] = neg_k * w[5][i];
          }
        }
      }
      T (*tmp)[BLOCK] = cur;
      cur = nxt;
      nxt = tmp;
    }
    for (int s = 0; s < 6; ++s) std::memcpy(state + s * state_stride + c0, cur[s], nb * sizeof(T));
  }
  return invalid;
}

}  // namespace

extern "C" {

int retinatorch_kernel_version() { return 2; }

int64_t retinatorch_exponential_f64(int64_t c_begin, int64_t c_end, int64_t n_steps, const double* rate,
                                    int64_t rate_stride, double* out, int64_t out_stride, double* state,
                                    int64_t state_stride, const double* consts, int64_t max_m, double max_change) {
  return integrate<double>(c_begin, c_end, n_steps, rate, rate_stride, out, out_stride, state, state_stride,
                           consts, max_m, max_change);
}

int64_t retinatorch_exponential_f32(int64_t c_begin, int64_t c_end, int64_t n_steps, const float* rate,
                                    int64_t rate_stride, float* out, int64_t out_stride, float* state,
                                    int64_t state_stride, const double* consts, int64_t max_m, double max_change) {
  return integrate<float>(c_begin, c_end, n_steps, rate, rate_stride, out, out_stride, state, state_stride,
                          consts, max_m, max_change);
}

}  // extern "C"
