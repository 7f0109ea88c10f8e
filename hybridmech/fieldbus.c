// The 1 kHz fieldbus cycle of simulate.py, compiled: the same operations in the same order, so
// it logs the very bits of the numpy loop (tests/test_fieldbus.py holds it to that). Built by
// fieldbus.py against the MuJoCo that is installed, with -ffp-contract=off (no fused
// multiply-adds: numpy rounds every product).
//
// Arrays are C-contiguous doubles unless noted. n episodes, na actuated joints, K cycles,
// B frames per log block; "frame-major" inputs are (K, n, ...), logs are (n, B, ...).

#include <math.h>
#include <setjmp.h>
#include <stdio.h>
#include <string.h>

#include <mujoco/mujoco.h>

#define ERROR_SIZE 200

typedef struct {
  int n, na, nv, nM, nsite, nbody, njnt, ee;  // sizes; ee: the end-effector site
  int window, latency, substeps;              // drive velocity window, bus latency (cycles)
  int block;                                  // B
  double max_speed;                           // a faster joint has diverged
  int nstate;                                 // size of a state row (mjSTATE_INTEGRATION)
  mjModel** models;                           // (n) each episode's model (its own timestep)
  mjData** datas;                             // (n) the mjData each runs on: one per model
  double* states;                             // (n, nstate) each episode's state between runs
  const int* act;                             // (na) actuated dofs
  const int* actuator;                        // (na) the actuator driving each
  const double* res;                          // (na) encoder grid; 0: exact readings
  const double* inv_res;                      // (na) 1 / res (1 where res is 0)
  const double *kp, *kd, *limit, *inv_gear;   // (n, na)
  const double* substep;                      // (K, n) physics step of each cycle
  const double *ref, *dref;                   // (K, n, na)
  const unsigned char* drop;                  // (K, n) frame dropped
  double *q_ring, *t_ring, *cmd_ring;         // (W+1, n, na), (W+1, n), (L+1, n, na)
  double* applied;                            // (n, na) what each drive holds
  int* cycle;                                 // (n) the cycle each episode last began
  // logs, (n, B, ...)
  double *time, *q, *qd, *cmd, *applied_log, *qacc, *bias, *passive, *constraint, *actuation;
  double *M, *site_xpos, *xanchor, *ee_xmat;
  // the latest sample of the fields the feed-forward reads, (n, ...)
  double *s_site_xpos, *s_xpos, *s_xmat, *s_xaxis, *s_xanchor, *s_bias, *s_passive, *s_M;
} Chunk;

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

// Episode i, cycles [k0, k1) of the block that starts at cycle b0; tff (k1 - k0, n, na) is
// the feed-forward torque of each cycle. Returns 1 if the state diverged by the last cycle and
// that cycle is a check (check != 0), else 0.
static int run_episode(const Chunk* c, int i, int k0, int k1, int b0, const double* tff, int check) {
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
    const double* ref = c->ref + ((size_t)k * n + i) * na;
    const double* dref = c->dref + ((size_t)k * n + i) * na;
    const double* ff = tff + ((size_t)(k - k0) * n + i) * na;
    double* cmd = c->cmd_ring + ((size_t)(k % (L + 1)) * n + i) * na;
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

    // the bus: the command of cycle k - L arrives, unless this frame is dropped
    if (!c->drop[(size_t)k * n + i]) {
      const double* fresh = k >= L ? c->cmd_ring + ((size_t)((k - L) % (L + 1)) * n + i) * na : applied;
      copy(applied, fresh, na);
    }
    copy(c->applied_log + f * na, applied, na);
    for (int a = 0; a < na; a++) d->ctrl[c->actuator[a]] = applied[a];

    m->opt.timestep = c->substep[(size_t)k * n + i];
    mj_step(m, d);
    log_derived(c, d, i, j);
    for (int s = 1; s < c->substeps; s++) mj_step(m, d);
  }
  keep_sample(c, d, i);
  mj_getState(m, d, state, mjSTATE_INTEGRATION);
  if (!check) return 0;
  double fastest = 0.0;
  for (int v = 0; v < nv; v++) {
    if (!isfinite(d->qpos[v]) || !isfinite(d->qvel[v])) return 1;
    double speed = fabs(d->qvel[v]);
    fastest = speed > fastest ? speed : fastest;
  }
  return !(fastest < c->max_speed);
}

// mju_error inside mj_step returns here (MuJoCo's default handler would exit the process)
static jmp_buf on_error;
static char error_text[ERROR_SIZE];

static void catch_error(const char* message) {
  snprintf(error_text, sizeof(error_text), "%s", message);
  longjmp(on_error, 1);
}

// Cycles [k0, k1) of every live episode (alive[i] != 0), one episode after the other. status[i]: 0 running, 1 its state diverged (checked after the last
// cycle when check != 0), 2 MuJoCo raised an error, whose message is in errors[i].
void hm_run(const Chunk* c, int k0, int k1, int b0, const double* tff, int check,
            const unsigned char* alive, unsigned char* status, char (*errors)[ERROR_SIZE]) {
  void (*previous)(const char*) = mju_user_error;
  mju_user_error = catch_error;
  for (int i = 0; i < c->n; i++) {
    if (!alive[i]) continue;
    if (setjmp(on_error)) {  // the episode is not stepped again: its mjData's stack may be left marked
      status[i] = 2;
      memcpy(errors[i], error_text, ERROR_SIZE);
      continue;
    }
    status[i] = (unsigned char)run_episode(c, i, k0, k1, b0, tff, check);
  }
  mju_user_error = previous;
}
