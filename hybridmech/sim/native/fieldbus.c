// The 1 kHz fieldbus cycle of numpy_loop.py, compiled: the same operations in the same order, so
// it logs the very bits of the numpy loop (tests/sim/test_fieldbus.py holds it to that). Built by
// fieldbus.py against the MuJoCo that is installed, with -ffp-contract=off (no fused
// multiply-adds: numpy rounds every product). The structs the binding fills (Chunk, Post, Sink,
// ...) are in fieldbus.h; hm_layout() at the end tells the binding how they were laid out.
//
// Arrays are C-contiguous doubles unless noted. n episodes, na actuated joints, K cycles,
// B frames per log block; inputs are (n, K, ...), logs (n, B, ...): episode-major.

#include <errno.h>
#include <math.h>
#include <setjmp.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>

#include <mujoco/mujoco.h>

#include "fieldbus.h"  // Chunk, Post, Sink, ...: the structs the binding mirrors

static void copy(double* dst, const double* src, int count) {
  memcpy(dst, src, sizeof(double) * count);
}

// MuJoCo's fields after a step describe the state the step started from: the cycle's frame j
static void log_derived(const Chunk* c, const mjData* d, int i, int j) {
  int nv = c->nv;
  size_t f = (size_t)i * c->block + j;
  copy(c->qacc + f * nv, d->qacc, nv);
  copy(c->bias + f * nv, d->qfrc_bias, nv);
  copy(c->passive + f * nv, d->qfrc_passive, nv);
  copy(c->constraint + f * nv, d->qfrc_constraint, nv);
  copy(c->actuation + f * nv, d->qfrc_actuator, nv);
  copy(c->M + f * c->nM, d->M, c->nM);
  copy(c->site_xpos + f * 3 * c->nsite, d->site_xpos, 3 * c->nsite);
  copy(c->xanchor + f * 3 * c->njnt, d->xanchor, 3 * c->njnt);
  copy(c->ee_xmat + f * 9, d->site_xmat + 9 * c->ee, 9);
}

static void keep_sample(const Chunk* c, const mjData* d, int i) {
  copy(c->s_site_xpos + (size_t)i * 3 * c->nsite, d->site_xpos, 3 * c->nsite);
  copy(c->s_xpos + (size_t)i * 3 * c->nbody, d->xpos, 3 * c->nbody);
  copy(c->s_xmat + (size_t)i * 9 * c->nbody, d->xmat, 9 * c->nbody);
  copy(c->s_xaxis + (size_t)i * 3 * c->njnt, d->xaxis, 3 * c->njnt);
  copy(c->s_xanchor + (size_t)i * 3 * c->njnt, d->xanchor, 3 * c->njnt);
  copy(c->s_bias + (size_t)i * c->nv, d->qfrc_bias, c->nv);
  copy(c->s_passive + (size_t)i * c->nv, d->qfrc_passive, c->nv);
  copy(c->s_M + (size_t)i * c->nM, d->M, c->nM);
}

// ---------------------------------------------------------------------------------------------
// The feed-forward's model terms, as simulate._Kinematics computes them in numpy: every sum in
// the same order (numpy's reference spells its sums out term by term for this).

typedef struct {
  const double *site_xpos, *xpos, *xmat, *xaxis, *xanchor, *bias, *passive, *M;
} Fields;

// A x = b for symmetric positive definite A (m, m) and nrhs columns b (m, nrhs), by Cholesky;
// x overwrites b. simulate._cholesky_solve does the same operations.
static void cholesky_solve(int m, int nrhs, const double* A, double* b) {
  double L[m * m];
  for (int j = 0; j < m; j++) {
    double d = A[j * m + j];
    for (int k = 0; k < j; k++) d = d - L[j * m + k] * L[j * m + k];
    L[j * m + j] = sqrt(d);
    for (int i = j + 1; i < m; i++) {
      double s = A[i * m + j];
      for (int k = 0; k < j; k++) s = s - L[i * m + k] * L[j * m + k];
      L[i * m + j] = s / L[j * m + j];
    }
  }
  for (int r = 0; r < nrhs; r++) {
    for (int i = 0; i < m; i++) {  // L y = b
      double s = b[i * nrhs + r];
      for (int k = 0; k < i; k++) s = s - L[i * m + k] * b[k * nrhs + r];
      b[i * nrhs + r] = s / L[i * m + i];
    }
    for (int i = m - 1; i >= 0; i--) {  // L^T x = y
      double s = b[i * nrhs + r];
      for (int k = i + 1; k < m; k++) s = s - L[k * m + i] * b[k * nrhs + r];
      b[i * nrhs + r] = s / L[i * m + i];
    }
  }
}

// the loop null-space basis N (nv, na): identity on the actuated rows, -(Jp^T Jp)^-1 Jp^T Ja on
// the passive ones, J the loop Jacobian: per end, the sum over the joints above it of
// axis x (p - anchor) (hinge) or axis (slide), first end +, second -
static void nullspace(const Chunk* c, const Fields* f, double* N) {
  int nv = c->nv, na = c->na, np = c->npassive, R = 3 * (c->nend / 2);
  memset(N, 0, sizeof(double) * nv * na);
  for (int a = 0; a < na; a++) N[c->act[a] * na + a] = 1.0;
  if (!R || !np) return;
  double jac[R * nv];
  for (int l = 0; l < c->nend / 2; l++) {
    double lever[2][nv][3];
    for (int s = 0; s < 2; s++) {
      int e = 2 * l + s;
      double p[3];
      if (c->end_site[e] >= 0) {
        copy(p, f->site_xpos + 3 * c->end_site[e], 3);
      } else {  // xpos + xmat anchor
        const double* x = f->xpos + 3 * c->end_body[e];
        const double* r = f->xmat + 9 * c->end_body[e];
        const double* a = c->end_anchor + 3 * e;
        for (int k = 0; k < 3; k++) p[k] = x[k] + (r[3 * k] * a[0] + r[3 * k + 1] * a[1] + r[3 * k + 2] * a[2]);
      }
      for (int j = 0; j < c->njnt; j++) {
        const double* ax = f->xaxis + 3 * j;
        double d[3] = {p[0] - f->xanchor[3 * j], p[1] - f->xanchor[3 * j + 1], p[2] - f->xanchor[3 * j + 2]};
        double v[3] = {ax[1] * d[2] - ax[2] * d[1], ax[2] * d[0] - ax[0] * d[2], ax[0] * d[1] - ax[1] * d[0]};
        double sign = c->end_sign[e * c->njnt + j];
        for (int k = 0; k < 3; k++) lever[s][j][k] = (c->is_hinge[j] ? v[k] : ax[k]) * sign;
      }
    }
    for (int k = 0; k < 3; k++)
      for (int j = 0; j < nv; j++) jac[(3 * l + k) * nv + j] = lever[0][j][k] + lever[1][j][k];
  }
  double A[np * np], B[np * na];
  for (int p = 0; p < np; p++) {
    for (int q = 0; q < np; q++) {
      double s = 0.0;
      for (int r = 0; r < R; r++) s += jac[r * nv + c->passive_dofs[p]] * jac[r * nv + c->passive_dofs[q]];
      A[p * np + q] = s;
    }
    for (int a = 0; a < na; a++) {
      double s = 0.0;
      for (int r = 0; r < R; r++) s += jac[r * nv + c->passive_dofs[p]] * jac[r * nv + c->act[a]];
      B[p * na + a] = s;
    }
  }
  cholesky_solve(np, na, A, B);
  for (int p = 0; p < np; p++)
    for (int a = 0; a < na; a++) N[c->passive_dofs[p] * na + a] = -B[p * na + a];
}

// ff_bias = N^T (bias - passive) and, for inverse dynamics, reduced = N^T M N of episode i
static void refresh_feedforward(const Chunk* c, int i, const Fields* f) {
  int nv = c->nv, na = c->na;
  double N[nv * na];
  nullspace(c, f, N);
  double* bias = c->ff_bias + (size_t)i * na;
  for (int a = 0; a < na; a++) {
    double s = 0.0;
    for (int v = 0; v < nv; v++) s += N[v * na + a] * (f->bias[v] - f->passive[v]);
    bias[a] = s;
  }
  if (c->feedforward != 2) return;
  double MN[nv * na];
  for (int v = 0; v < nv; v++)
    for (int a = 0; a < na; a++) {
      double s = 0.0;
      for (int u = 0; u < nv; u++) s += (c->m_index[v * nv + u] < 0 ? 0.0 : f->M[c->m_index[v * nv + u]]) * N[u * na + a];
      MN[v * na + a] = s;
    }
  double* reduced = c->reduced + (size_t)i * na * na;
  for (int a = 0; a < na; a++)
    for (int b = 0; b < na; b++) {
      double s = 0.0;
      for (int v = 0; v < nv; v++) s += N[v * na + a] * MN[v * na + b];
      reduced[a * na + b] = s;
    }
}

static Fields sampled(const Chunk* c, int i) {
  return (Fields){c->s_site_xpos + (size_t)i * 3 * c->nsite, c->s_xpos + (size_t)i * 3 * c->nbody, c->s_xmat + (size_t)i * 9 * c->nbody,
                  c->s_xaxis + (size_t)i * 3 * c->njnt, c->s_xanchor + (size_t)i * 3 * c->njnt, c->s_bias + (size_t)i * c->nv,
                  c->s_passive + (size_t)i * c->nv, c->s_M + (size_t)i * c->nM};
}

static Fields current(const mjData* d) {
  return (Fields){d->site_xpos, d->xpos, d->xmat, d->xaxis, d->xanchor, d->qfrc_bias, d->qfrc_passive, d->M};
}

// The feed-forward's fields from the controller's model (ff_model: the nominal configuration, as
// a real drive knows it) at episode i's latest sample: the very calls mj_step makes first, so
// on the episode's own model they are the bits current() reads.
static Fields controller_fields(const Chunk* c, int i) {
  const double* s = c->ff_state + (size_t)i * 2 * c->nv;
  mjData* d = c->ff_data;
  copy(d->qpos, s, c->nv);
  copy(d->qvel, s + c->nv, c->nv);
  mj_fwdPosition(c->ff_model, d);
  mj_fwdVelocity(c->ff_model, d);
  return current(d);
}

static int diverged(const Chunk* c, const mjData* d) {
  double fastest = 0.0;
  for (int v = 0; v < c->nv; v++) {
    if (!isfinite(d->qpos[v]) || !isfinite(d->qvel[v])) return 1;
    double speed = fabs(d->qvel[v]);
    fastest = speed > fastest ? speed : fastest;
  }
  return !(fastest < c->max_speed);
}

// Episode i, cycles [k0, k1) of the block that starts at cycle b0. Returns 1 if its state
// diverged (checked after every check_cycles cycles; c->cycle[i] is the cycle), else 0.
static int run_episode(const Chunk* c, int i, int k0, int k1, int b0) {
  int n = c->n, na = c->na, nv = c->nv, W = c->window, L = c->latency;
  mjModel* m = c->models[i];
  mjData* d = c->datas[i];
  double* state = c->states + (size_t)i * c->nstate;
  // as mujoco.batch does: episodes share a hot mjData and keep only their state rows apart
  mj_setState(m, d, state, mjSTATE_INTEGRATION);
  const double* kp = c->kp + (size_t)i * na;
  const double* kd = c->kd + (size_t)i * na;
  const double* limit = c->limit + (size_t)i * na;
  const double* inv_gear = c->inv_gear + (size_t)i * na;
  double* applied = c->applied + (size_t)i * na;
  for (int k = k0; k < k1; k++) {
    int j = k - b0;
    c->cycle[i] = k;
    size_t f = (size_t)i * c->block + j;  // the frame's row in the logs
    double t = d->time;
    c->time[f] = t;
    copy(c->q + f * nv, d->qpos, nv);
    copy(c->qd + f * nv, d->qvel, nv);
    c->t_ring[(size_t)(k % (W + 1)) * n + i] = t;

    // the drive's measurement: quantized position, velocity over the window by timestamps
    double* q_meas = c->q_ring + ((size_t)(k % (W + 1)) * n + i) * na;
    int past = (k - W > 0 ? k - W : 0) % (W + 1);
    const double* q_past = c->q_ring + ((size_t)past * n + i) * na;
    double elapsed = t - c->t_ring[(size_t)past * n + i];
    // the controller: tau = tff + kp (ref - q_meas) + kd (dref - v_meas), clipped
    const double* ref = c->ref + ((size_t)i * c->cycles + k) * na;
    const double* dref = c->dref + ((size_t)i * c->cycles + k) * na;
    double* cmd = c->cmd_ring + ((size_t)(k % (L + 1)) * n + i) * na;
    // the feed-forward's model terms, from the latest sample: MuJoCo's fields of the last step
    // (at the start of a run they belong to another episode: the sample kept for this one)
    if (c->feedforward && k % c->period == 0) {
      Fields f = c->ff_model ? controller_fields(c, i) : k == k0 ? sampled(c, i) : current(d);
      refresh_feedforward(c, i, &f);
      if (k == 0)  // before the first command arrives the drive holds the home pose
        for (int a = 0; a < na; a++) {
          double tau = c->ff_bias[(size_t)i * na + a];
          tau = tau < -limit[a] ? -limit[a] : tau;
          tau = tau > limit[a] ? limit[a] : tau;
          applied[a] = tau * inv_gear[a];
        }
    }
    if (c->ff_model) {  // this cycle's sample, for the next refresh
      copy(c->ff_state + (size_t)i * 2 * nv, d->qpos, nv);
      copy(c->ff_state + (size_t)i * 2 * nv + nv, d->qvel, nv);
    }
    double ff[na];
    const double* ddref = c->ddref + ((size_t)i * c->cycles + k) * na;
    const double* reduced = c->reduced + (size_t)i * na * na;
    for (int a = 0; a < na; a++) {
      ff[a] = c->ff_bias[(size_t)i * na + a];
      if (c->feedforward == 2)
        for (int b = 0; b < na; b++) ff[a] += reduced[a * na + b] * ddref[b];
    }
    for (int a = 0; a < na; a++) {
      double x = d->qpos[c->act[a]];
      q_meas[a] = c->res[a] > 0 ? rint(x * c->inv_res[a]) * c->res[a] : x;
      double v = k ? (q_meas[a] - q_past[a]) / elapsed : 0.0;
      double tau = ff[a];
      tau += kp[a] * (ref[a] - q_meas[a]);
      tau += kd[a] * (dref[a] - v);
      tau = tau < -limit[a] ? -limit[a] : tau;  // as np.maximum / np.minimum: NaN passes
      tau = tau > limit[a] ? limit[a] : tau;
      cmd[a] = tau * inv_gear[a];
    }
    copy(c->cmd + f * na, cmd, na);
    // the reference this cycle's command was computed from, as the controller read it
    copy(c->ref_log + f * na, ref, na);
    copy(c->dref_log + f * na, dref, na);
    copy(c->ddref_log + f * na, ddref, na);

    // the bus: the command of cycle k - L arrives, unless this frame is dropped
    if (!c->drop[(size_t)i * c->cycles + k]) {
      const double* fresh = k >= L ? c->cmd_ring + ((size_t)((k - L) % (L + 1)) * n + i) * na : applied;
      copy(applied, fresh, na);
    }
    copy(c->applied_log + f * na, applied, na);
    for (int a = 0; a < na; a++) d->ctrl[c->actuator[a]] = applied[a];

    m->opt.timestep = c->substep[(size_t)i * c->cycles + k];
    if (c->forward_at_sample) {  // RK4 & co. leave their last stage's fields: compute the sample's own
      mj_forward(m, d);
      log_derived(c, d, i, j);
      for (int s = 0; s < c->substeps; s++) mj_step(m, d);
    } else {  // Euler, implicit, implicitfast: the step's fields describe its start state
      mj_step(m, d);
      log_derived(c, d, i, j);
      for (int s = 1; s < c->substeps; s++) mj_step(m, d);
    }
    if ((k + 1) % c->check_cycles == 0 && diverged(c, d)) return 1;
  }
  keep_sample(c, d, i);
  mj_getState(m, d, state, mjSTATE_INTEGRATION);
  return 0;
}

// mju_error inside mj_step returns here (MuJoCo's default handler would exit the process)
static jmp_buf on_error;
static char error_text[ERROR_SIZE];

static void catch_error(const char* message) {
  snprintf(error_text, sizeof(error_text), "%s", message);
  longjmp(on_error, 1);
}

// Cycles [k0, k1) of every live episode (alive[i] != 0), one episode after the other. status[i]:
// 0 running, 1 its state diverged, 2 MuJoCo raised an error, whose message is in errors[i]; a
// failed episode stops at cycle[i].
void hm_run(const Chunk* c, int k0, int k1, int b0, const unsigned char* alive, unsigned char* status,
            char (*errors)[ERROR_SIZE]) {
  void (*previous)(const char*) = mju_user_error;
  mju_user_error = catch_error;
  for (int i = 0; i < c->n; i++) {
    if (!alive[i]) continue;
    if (setjmp(on_error)) {  // the episode is not stepped again: its mjData's stack may be left marked
      status[i] = 2;
      memcpy(errors[i], error_text, ERROR_SIZE);
      continue;
    }
    status[i] = (unsigned char)run_episode(c, i, k0, k1, b0);
  }
  mju_user_error = previous;
}

// ---------------------------------------------------------------------------------------------
// A block's schema channels from its logs, their checks and running statistics: post.py's
// BlockPost for one episode (hm_episode), the channels bit for bit (same operations, same order).

static double quantized(double x, double res, double inv_res) {
  return res > 0 ? rint(x * inv_res) * res : x;
}

static double np_max(double a, double b) { return (a >= b || isnan(a)) ? a : b; }  // np.maximum: NaN wins
static double np_min(double a, double b) { return (a <= b || isnan(a)) ? a : b; }

// simulate.mat_to_quat of one row-major rotation matrix
static void mat_to_quat(const double* r, double* quat) {
  double t[4] = {r[0] + r[4] + r[8], r[0] - r[4] - r[8], -r[0] + r[4] - r[8], -r[0] - r[4] + r[8]};
  int pick = 0;  // np.argmax: the first maximum (a NaN counts as one)
  for (int a = 1; a < 4 && !isnan(t[pick]); a++)
    if (t[a] > t[pick] || isnan(t[a])) pick = a;
  double s = sqrt(np_max(1.0 + t[pick], 1e-300)) * 2;
  double w, x, y, z;
  switch (pick) {
    case 0: w = s / 4, x = (r[7] - r[5]) / s, y = (r[2] - r[6]) / s, z = (r[3] - r[1]) / s; break;
    case 1: w = (r[7] - r[5]) / s, x = s / 4, y = (r[1] + r[3]) / s, z = (r[2] + r[6]) / s; break;
    case 2: w = (r[2] - r[6]) / s, x = (r[1] + r[3]) / s, y = s / 4, z = (r[5] + r[7]) / s; break;
    default: w = (r[3] - r[1]) / s, x = (r[2] + r[6]) / s, y = (r[5] + r[7]) / s, z = s / 4;
  }
  double norm = sqrt(w * w + x * x + y * y + z * z);
  double sign = w / norm < 0 ? -1.0 : 1.0;
  quat[0] = w / norm * sign, quat[1] = x / norm * sign, quat[2] = y / norm * sign, quat[3] = z / norm * sign;
}

static void post_channels(const Post* p, int i, int b0, int b) {
  int nv = p->nv, na = p->na, W = p->window;
  size_t row = (size_t)i * p->block;  // the episode's first frame in the block buffers
  double* carry_q = p->carry_q + (size_t)i * W * nv;
  double* carry_t = p->carry_t + (size_t)i * W;
  for (int j = 0; j < b; j++) {
    size_t f = row + j;
    int k = b0 + j;
    const double* qx = p->q_exact + f * nv;
    double* q = p->q + f * nv;
    for (int v = 0; v < nv; v++) q[v] = quantized(qx[v], p->res[v], p->inv_res[v]);
    // the drive's window velocity, reaching back into the carry of earlier blocks
    int past = k - W > 0 ? k - W : 0;
    const double *q_past, *t_past;
    if (past >= b0) {
      q_past = p->q + (row + past - b0) * nv, t_past = p->time + row + past - b0;
    } else {
      q_past = carry_q + (size_t)(W - (b0 - past)) * nv, t_past = carry_t + W - (b0 - past);
    }
    double elapsed = p->time[f] - *t_past;
    double* qd = p->qd + f * nv;
    for (int v = 0; v < nv; v++) qd[v] = elapsed > 0 ? (q[v] - q_past[v]) / elapsed : 0.0;
    // the torque sensor: noise, then resolution, on the actuated joints
    double* tau = p->tau + f * nv;
    const double* noise = p->noise + ((size_t)i * p->cycles + k) * na;
    memset(tau, 0, sizeof(double) * nv);
    for (int a = 0; a < na; a++) {
      double x = p->tau_exact[f * nv + p->act[a]] + noise[a];
      tau[p->act[a]] = quantized(x, p->torque_res, p->inv_torque_res);
    }
    const double* sparse = p->M_sparse + f * p->nM;
    for (int e = 0; e < nv * nv; e++) p->M[f * nv * nv + e] = p->m_index[e] < 0 ? 0.0 : sparse[p->m_index[e]];
    const double* sites = p->site_xpos + f * 3 * p->nsite;
    copy(p->ee_pos + f * 3, sites + 3 * p->ee, 3);
    mat_to_quat(p->ee_xmat + f * 9, p->ee_quat + f * 4);
    for (int l = 0; l < p->nloop; l++) {
      const double* pa = sites + 3 * p->loop_sites[2 * l];
      const double* pb = sites + 3 * p->loop_sites[2 * l + 1];
      double dx = pa[0] - pb[0], dy = pa[1] - pb[1], dz = pa[2] - pb[2];
      p->loop_gap[f * p->nloop + l] = sqrt(dx * dx + dy * dy + dz * dz);
    }
    p->dt_out[f] = p->dt[(size_t)i * p->cycles + k];
    p->dropped[f] = p->drop[(size_t)i * p->cycles + k];
  }
  // the carry: the last W frames of (carry, block), right-aligned; ascending order reads each
  // source before it is overwritten
  int c = b0 < W ? b0 : W, keep = c + b < W ? c + b : W;
  for (int r = 0; r < keep; r++) {
    int g = b0 + b - keep + r;  // frame number
    const double* q = g >= b0 ? p->q + (row + g - b0) * nv : carry_q + (size_t)(W - (b0 - g)) * nv;
    double t = g >= b0 ? p->time[row + g - b0] : carry_t[W - (b0 - g)];
    memmove(carry_q + (size_t)(W - keep + r) * nv, q, sizeof(double) * nv);
    carry_t[W - keep + r] = t;
  }
}

// partial_stats of the block, merged into the running statistics as merge_stats does. Frames
// outer and columns inner, a tile of columns at a time: each column's sums still run over the
// frames in order, but the columns are independent lanes the compiler vectorizes. np.minimum
// and np.maximum let a NaN win: counted apart, so that the min/max lanes stay plain compares.
enum { TILE = 64 };

static void post_stats(const Post* p, int i, int b0, int b) {
  for (int s = 0; s < p->nstat; s++) {
    const Stat* st = p->stats + s;
    int w = st->width;
    const double* x = st->src + (size_t)i * p->block * w;
    for (int c0 = 0; c0 < w; c0 += TILE) {
      int n = w - c0 < TILE ? w - c0 : TILE;
      double first[TILE], low[TILE], high[TILE], total[TILE], squares[TILE], nans[TILE];
      for (int c = 0; c < n; c++)
        first[c] = low[c] = high[c] = x[c0 + c], total[c] = squares[c] = nans[c] = 0.0;
      for (int j = 0; j < b; j++) {
        const double* row = x + (size_t)j * w + c0;
        for (int c = 0; c < n; c++) {
          double v = row[c], d = v - first[c];
          low[c] = v < low[c] ? v : low[c];
          high[c] = v > high[c] ? v : high[c];
          nans[c] += v != v;
          total[c] += d;
          squares[c] += d * d;
        }
      }
      for (int c = 0; c < n; c++) {
        if (nans[c]) low[c] = high[c] = NAN;
        double mean = first[c] + total[c] / b, m2 = np_max(squares[c] - total[c] * total[c] / b, 0.0);
        size_t o = (size_t)i * w + c0 + c;
        if (b0 == 0) {
          st->mean[o] = mean, st->m2[o] = m2, st->min[o] = low[c], st->max[o] = high[c];
        } else {
          long long n_a = b0, n_b = b, total_n = n_a + n_b;
          double delta = mean - st->mean[o];
          st->mean[o] = st->mean[o] + delta * ((double)n_b / (double)total_n);
          st->m2[o] = st->m2[o] + m2 + delta * delta * ((double)(n_a * n_b) / (double)total_n);
          st->min[o] = np_min(st->min[o], low[c]), st->max[o] = np_max(st->max[o], high[c]);
        }
      }
    }
  }
}

// 0 if episode i's block passes; c + 1 if check channel c holds a non-finite value; -1 if a loop
// gap exceeds max_gap (the worst and its time in *gap, *when)
// 1 if any of x[0, n) is NaN or ±inf, i.e. has every exponent bit set: adding one to a full
// exponent field carries into the sign bit. Plain integer lanes without an early exit, so -O3
// vectorizes it (an isfinite() loop that returns at the first hit stays scalar: ~1 % of a step).
int hm_any_nonfinite(const double* x, size_t n) {
  const uint64_t exponent = 0x7FF0000000000000u, one = 0x0010000000000000u, sign = 0x8000000000000000u;
  uint64_t bad = 0;
  for (size_t e = 0; e < n; e++) {
    uint64_t bits;
    memcpy(&bits, x + e, sizeof bits);
    bad |= (bits & exponent) + one;
  }
  return (bad & sign) != 0;
}

// The C library's sin, cos and pow over n doubles, for ``libm.py``: numpy's own loops pick SIMD
// kernels by CPU, whose last bits differ; these are the functions MuJoCo calls, the same everywhere.
void hm_sin(const double* x, double* y, size_t n) {
  for (size_t i = 0; i < n; i++) y[i] = sin(x[i]);
}

void hm_cos(const double* x, double* y, size_t n) {
  for (size_t i = 0; i < n; i++) y[i] = cos(x[i]);
}

void hm_pow(const double* x, double e, double* y, size_t n) {
  for (size_t i = 0; i < n; i++) y[i] = pow(x[i], e);
}

static int post_checks(const Post* p, int i, int b, double* gap, double* when) {
  for (int c = 0; c < p->ncheck; c++) {
    int w = p->check_width[c];
    if (hm_any_nonfinite(p->check[c] + (size_t)i * p->block * w, (size_t)b * w)) return c + 1;
  }
  if (!p->nloop) return 0;
  int worst = 0;
  const double* g = p->loop_gap + (size_t)i * p->block * p->nloop;
  double most = -INFINITY;
  for (int j = 0; j < b; j++)
    for (int l = 0; l < p->nloop; l++)
      if (g[j * p->nloop + l] > most) most = g[j * p->nloop + l], worst = j;
  if (!(most > p->max_gap)) return 0;
  *gap = most, *when = p->time[(size_t)i * p->block + worst];
  return -1;
}

// ---------------------------------------------------------------------------------------------
// Checksummed scatter write of a block: dataset.RawWriter.block.

// CRC-32 (the same checksum either way): zlib's crc32, or libdeflate's, which folds with
// carry-less multiplication (~5x zlib's speed here)
typedef unsigned long (*ZlibCrc32)(unsigned long crc, const unsigned char* buf, unsigned int len);
typedef unsigned int (*DeflateCrc32)(unsigned int crc, const void* buf, size_t len);

// Frames [start, start + b) of the columns' row r into file row slot: each column's bytes are
// CRC-32'd onto its entry of crcs (ncol), then written. Returns 0, or the errno of a failed write.
static int write_row(const Sink* s, int r, long long slot, long long start, long long b, unsigned int* crcs) {
  for (int c = 0; c < s->ncol; c++) {
    const Column* col = s->cols + c;
    if (!col->frame_bytes) continue;
    const unsigned char* src = col->base + r * col->episode_stride;
    size_t size = (size_t)(b * col->frame_bytes);
    crcs[c] = s->crc32_kind ? ((DeflateCrc32)s->crc32)(crcs[c], src, size)
                            : (unsigned int)((ZlibCrc32)s->crc32)(crcs[c], src, (unsigned int)size);
    long long at = col->offset + (slot * s->frames_per_episode + start) * col->frame_bytes;
    if (s->fd < 0) {
      memcpy((unsigned char*)(size_t)at, src, size);
      continue;
    }
    while (size) {
      ssize_t done = pwrite(s->fd, src, size, (off_t)at);
      if (done < 0) {
        if (errno == EINTR) continue;
        return errno;
      }
      src += done, size -= (size_t)done, at += done;
    }
  }
  return 0;
}

// Frames [start, start + b) of nrows episodes (the columns' rows) into file rows slot, each
// one's CRC-32s carried on in crcs (n, ncol) row pos[r]: dataset.RawWriter.block. Returns 0, or
// the errno of the write that failed.
int hm_write(const Sink* s, int nrows, const long long* pos, const long long* slot, long long start, long long b, unsigned int* crcs) {
  for (int r = 0; r < nrows; r++) {
    int err = write_row(s, r, slot[r], start, b, crcs + (size_t)pos[r] * s->ncol);
    if (err) return err;
  }
  return 0;
}

// ---------------------------------------------------------------------------------------------
// A whole episode, block by block: the cycles, then the block's channels, statistics and
// checks, then its CRC-32 and write, while the block is still in cache.

void hm_episode(const Chunk* c, const Post* p, const Sink* s, int i, long long slot, unsigned int* crcs, Outcome* out) {
  void (*previous)(const char*) = mju_user_error;
  mju_user_error = catch_error;
  memset(out, 0, sizeof(*out));
  if (setjmp(on_error)) {  // the episode is not stepped again: its mjData's stack may be left marked
    mju_user_error = previous;
    out->status = 2, out->cycle = c->cycle[i];
    memcpy(out->error, error_text, ERROR_SIZE);
    return;
  }
  int K = c->cycles, B = c->block;
  for (int b0 = 0; b0 < K; b0 += B) {
    int b = K - b0 < B ? K - b0 : B;
    if (run_episode(c, i, b0, b0 + b, b0)) {
      out->status = 1, out->cycle = c->cycle[i];
      break;
    }
    post_channels(p, i, b0, b);
    post_stats(p, i, b0, b);
    out->verdict = post_checks(p, i, b, &out->gap, &out->when);
    if (out->verdict) {
      out->status = 3;
      break;
    }
    out->errnum = write_row(s, i, slot, b0, b, crcs);
    if (out->errnum) {
      out->status = 4;
      break;
    }
  }
  out->cycle = c->cycle[i];
  mju_user_error = previous;
}

// ---------------------------------------------------------------------------------------------
// The layout of the shared structs as this build compiled them, from the same field lists that
// declare them (fieldbus.h): the binding checks its ctypes mirrors against it at load.

#define HM_STRINGIFY(x) #x
#define HM_NAME(x) HM_STRINGIFY(x)
// each row names HM_STRUCT, defined to each struct in turn below
#define HM_OWN_ROW {HM_NAME(HM_STRUCT), NULL, 0, sizeof(HM_STRUCT)},
#define HM_ROW(type, name) {HM_NAME(HM_STRUCT), #name, offsetof(HM_STRUCT, name), sizeof(((HM_STRUCT*)0)->name)},
#define HM_ARRAY_ROW(type, name, count) HM_ROW(type, name)

static const HmLayout layout[] = {
#define HM_STRUCT Chunk
    HM_OWN_ROW HM_CHUNK_FIELDS(HM_ROW, HM_ARRAY_ROW)
#undef HM_STRUCT
#define HM_STRUCT Stat
    HM_OWN_ROW HM_STAT_FIELDS(HM_ROW, HM_ARRAY_ROW)
#undef HM_STRUCT
#define HM_STRUCT Post
    HM_OWN_ROW HM_POST_FIELDS(HM_ROW, HM_ARRAY_ROW)
#undef HM_STRUCT
#define HM_STRUCT Column
    HM_OWN_ROW HM_COLUMN_FIELDS(HM_ROW, HM_ARRAY_ROW)
#undef HM_STRUCT
#define HM_STRUCT Sink
    HM_OWN_ROW HM_SINK_FIELDS(HM_ROW, HM_ARRAY_ROW)
#undef HM_STRUCT
#define HM_STRUCT Outcome
    HM_OWN_ROW HM_OUTCOME_FIELDS(HM_ROW, HM_ARRAY_ROW)
#undef HM_STRUCT
};

const HmLayout* hm_layout(int* count) {
  *count = (int)(sizeof(layout) / sizeof(layout[0]));
  return layout;
}
