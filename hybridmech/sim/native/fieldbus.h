// The structs fieldbus.c shares with its ctypes binding, fieldbus.py, each field listed once.
//
// Each struct's fields are an X-macro: the struct is declared from its list, and so is the layout
// table hm_layout() hands the binding at load (fieldbus.c), so the table cannot forget a field.
// The binding compares the table with its ctypes mirrors and refuses to run on a mismatch: a
// mirror that drifted would otherwise write into the wrong bytes without a word.
//
// In a list, F(type, name) is a field and A(type, name, count) an array of count. Comments in the
// lists are /* */: a // comment would swallow the line spliced on after its backslash.
// Arrays are C-contiguous doubles unless noted; n episodes, na actuated joints, K cycles, B
// frames per log block, W the velocity window, L the bus latency; (n, B, ...): episode-major.

#ifndef HYBRIDMECH_FIELDBUS_H
#define HYBRIDMECH_FIELDBUS_H

#include <mujoco/mujoco.h>

#define ERROR_SIZE 200  // bytes of a MuJoCo error message kept; fieldbus.py's ERROR_SIZE

// A deliberate drift for tests/sim/test_native_layout.py: a field the binding does not know.
// It fills Chunk's padding before max_speed, so no offset and no sizeof moves: only the names
// give it away.
#ifdef HM_LAYOUT_DRIFT_TEST
#define HM_DRIFT(F) F(int, drift_test)
#else
#define HM_DRIFT(F)
#endif

// One chunk of episodes for the 1 kHz loop (hm_run, hm_episode).
#define HM_CHUNK_FIELDS(F, A)                                                                       \
  /* sizes; ee: the end-effector site */                                                            \
  F(int, n) F(int, na) F(int, nv) F(int, nM) F(int, nsite) F(int, nbody) F(int, njnt) F(int, ee)    \
  F(int, window) F(int, latency) F(int, substeps) /* velocity window, bus latency (cycles) */       \
  F(int, block) F(int, cycles)                    /* B, K */                                        \
  HM_DRIFT(F)                                                                                       \
  F(double, max_speed)                            /* a faster joint has diverged */                 \
  F(int, nstate)                                  /* size of a state row (mjSTATE_INTEGRATION) */   \
  F(mjModel**, models)                            /* (n) each episode's model (its own timestep) */ \
  F(mjData**, datas)                              /* (n) the mjData each runs on: one per model */  \
  F(mjModel*, ff_model)                           /* the controller's model; NULL: each its own */  \
  F(mjData*, ff_data)                             /* ff_model's mjData */                           \
  F(double*, ff_state)                            /* (n, 2 nv) latest sample's qpos, qvel for it */ \
  F(double*, states)                              /* (n, nstate) each episode's state */            \
  F(const int*, act)                              /* (na) actuated dofs */                          \
  F(const int*, actuator)                         /* (na) the actuator driving each */              \
  F(const double*, res)                           /* (na) encoder grid; 0: exact readings */        \
  F(const double*, inv_res)                       /* (na) 1 / res (1 where res is 0) */             \
  F(const double*, kp) F(const double*, kd)       /* (n, na) */                                     \
  F(const double*, limit) F(const double*, inv_gear)                                                \
  F(const double*, substep)                       /* (n, K) physics step of each cycle */           \
  F(const double*, ref) F(const double*, dref)    /* (n, K, na) */                                  \
  F(const unsigned char*, drop)                   /* (n, K) frame dropped */                        \
  F(double*, q_ring) F(double*, t_ring)           /* (W+1, n, na), (W+1, n) */                      \
  F(double*, cmd_ring)                            /* (L+1, n, na) */                                \
  F(double*, applied)                             /* (n, na) what each drive holds */               \
  F(int*, cycle)                                  /* (n) the cycle each episode last began */       \
  F(int, check_cycles)                            /* the state is checked every this many cycles */ \
  F(int, forward_at_sample)                       /* 1: mj_forward at the sample before the step */ \
  /* the feed-forward: 0 none, 1 gravity (bias), 2 inverse dynamics; refreshed every period */      \
  F(int, feedforward) F(int, period)                                                                \
  F(int, npassive) F(int, nend)                   /* passive dofs; loop ends (two per loop) */      \
  F(const int*, passive_dofs)                     /* (npassive) */                                  \
  F(const int*, end_site) F(const int*, end_body) /* (nend) each end's site, or -1 and its body */  \
  F(const double*, end_anchor)                    /* (nend, 3) the point in the body's frame */     \
  F(const double*, end_sign)                      /* (nend, njnt) +1 / -1 on joints above each */   \
  F(const unsigned char*, is_hinge)               /* (njnt) else slide */                           \
  F(const int*, m_index)                          /* (nv, nv) entry of MuJoCo's sparse M; -1: 0 */  \
  F(const double*, ddref)                         /* (n, K, na) */                                  \
  F(double*, ff_bias)                             /* (n, na) N^T (c - passive) */                   \
  F(double*, reduced)                             /* (n, na, na) N^T M N */                         \
  /* logs, (n, B, ...) */                                                                           \
  F(double*, time) F(double*, q) F(double*, qd) F(double*, cmd) F(double*, applied_log)             \
  F(double*, qacc) F(double*, bias) F(double*, passive) F(double*, constraint)                      \
  F(double*, actuation) F(double*, M) F(double*, site_xpos) F(double*, xanchor) F(double*, ee_xmat) \
  F(double*, ref_log) F(double*, dref_log) F(double*, ddref_log) /* (n, B, na) reference read */    \
  /* the latest sample of the fields the feed-forward reads, (n, ...) */                            \
  F(double*, s_site_xpos) F(double*, s_xpos) F(double*, s_xmat) F(double*, s_xaxis)                 \
  F(double*, s_xanchor) F(double*, s_bias) F(double*, s_passive) F(double*, s_M)

// One channel's running statistics (Post.stats).
#define HM_STAT_FIELDS(F, A)                                                                        \
  F(const double*, src)                           /* (n, B, width): a log or a computed channel */  \
  F(int, width)                                   /* values per frame */                            \
  F(double*, mean) F(double*, m2)                 /* (n, width) over the frames so far */           \
  F(double*, min) F(double*, max)

// A block's post-processing: schema channels, checks and statistics (hm_episode).
#define HM_POST_FIELDS(F, A)                                                                        \
  F(int, n) F(int, block) F(int, cycles) F(int, nv) F(int, na) F(int, nM) F(int, nloop) F(int, ee)  \
  F(int, nsite) F(int, window)                                                                      \
  F(const int*, act)                              /* (na) dofs with a torque sensor */              \
  F(const double*, res)                           /* (nv) encoder grid of every joint (0: exact) */ \
  F(const double*, inv_res)                       /* (nv) its inverse (1 where 0) */                \
  F(double, torque_res) F(double, inv_torque_res)                                                   \
  F(const int*, m_index)                          /* (nv, nv) entry of MuJoCo's sparse M; -1: 0 */  \
  F(const int*, loop_sites)                       /* (nloop, 2) the two sites each loop joins */    \
  F(const double*, noise)                         /* (n, K, na) torque-sensor noise */              \
  F(const double*, dt)                            /* (n, K) duration of each cycle */               \
  F(const unsigned char*, drop)                   /* (n, K) */                                      \
  F(double, max_gap)                              /* a larger loop gap fails the episode */         \
  /* logs of the block, (n, B, ...) */                                                              \
  F(const double*, time) F(const double*, q_exact) F(const double*, tau_exact)                      \
  F(const double*, M_sparse) F(const double*, site_xpos) F(const double*, ee_xmat)                  \
  /* channels computed here, (n, B, ...) */                                                         \
  F(double*, q) F(double*, qd) F(double*, tau) F(double*, M) F(double*, ee_pos) F(double*, ee_quat) \
  F(double*, loop_gap) F(double*, dt_out) F(unsigned char*, dropped)                                \
  F(double*, carry_q) F(double*, carry_t)         /* (n, W, nv), (n, W): last W frames of q, t */ \
  F(int, ncheck)                                  /* float channels checked for non-finites */   \
  F(const double* const*, check)                  /* (ncheck) each (n, B, check_width[c]) */        \
  F(const int*, check_width)                                                                        \
  F(int, nstat)                                                                                     \
  F(const Stat*, stats)                           /* (nstat) */

// One channel of a checksummed scatter write (Sink.cols).
#define HM_COLUMN_FIELDS(F, A)                                                                      \
  F(const unsigned char*, base)                   /* frame 0 of row 0 */                            \
  F(long long, episode_stride)                    /* bytes from one row to the next */              \
  F(long long, frame_bytes)                       /* bytes of one frame */                          \
  F(long long, offset)                            /* file offset of frame 0 (its address, fd -1) */

// Where a block's channels go (hm_write, hm_episode).
#define HM_SINK_FIELDS(F, A)                                                                        \
  F(int, fd)                                      /* the file; -1: offsets are addresses */         \
  F(void*, crc32)                                 /* a ZlibCrc32 (kind 0) or a DeflateCrc32 (1) */  \
  F(int, crc32_kind)                                                                                \
  F(int, ncol)                                                                                      \
  F(const Column*, cols)                          /* (ncol) */                                      \
  F(long long, frames_per_episode)

// How hm_episode left an episode: fieldbus.py's EpisodeOutcome.
#define HM_OUTCOME_FIELDS(F, A)                                                                     \
  F(int, status)                                  /* 0 done 1 diverged 2 MuJoCo 3 check 4 write */ \
  F(int, cycle)                                   /* the last cycle it ran */                       \
  F(int, verdict)                                 /* status 3: as post_checks */                    \
  F(int, errnum)                                  /* status 4 */                                    \
  F(double, gap) F(double, when)                  /* status 3, verdict -1 */                        \
  A(char, error, ERROR_SIZE)                      /* status 2 */

#define HM_DECLARE(type, name) type name;
#define HM_DECLARE_ARRAY(type, name, count) type name[count];

typedef struct { HM_CHUNK_FIELDS(HM_DECLARE, HM_DECLARE_ARRAY) } Chunk;
typedef struct { HM_STAT_FIELDS(HM_DECLARE, HM_DECLARE_ARRAY) } Stat;
typedef struct { HM_POST_FIELDS(HM_DECLARE, HM_DECLARE_ARRAY) } Post;
typedef struct { HM_COLUMN_FIELDS(HM_DECLARE, HM_DECLARE_ARRAY) } Column;
typedef struct { HM_SINK_FIELDS(HM_DECLARE, HM_DECLARE_ARRAY) } Sink;
typedef struct { HM_OUTCOME_FIELDS(HM_DECLARE, HM_DECLARE_ARRAY) } Outcome;

// A row of the layout table: a struct's own row (field NULL, size its sizeof, offset 0), then
// one per field in declaration order; offsets and sizes in bytes.
typedef struct {
  const char* type;
  const char* field;
  long long offset, size;
} HmLayout;

// The layout of every struct above, as this build compiled it; *count rows.
const HmLayout* hm_layout(int* count);

#endif
