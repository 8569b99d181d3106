/* The real-time core's cycle where nothing unusual happened, in one foreign call
 * (softarmd/daemon/fast_cycle.py): the node's expected frames read and decoded, the mocap
 * frame read from its seqlock and given to the estimator, the limits
 * checked, the estimator's preparation and the compiled cycle step (cycle_step.c, passed in as
 * a pointer), the setpoint frames encoded into their preallocated wire buffers and sent, and
 * the pressure-tracking test. A command, any other datagram, a limit out of bounds or the
 * trajectory's end return FC_SLOW and the interpreter makes the cycle as it always has: both
 * paths are held to the same records and frames by the tests. Written for this project.
 */
#include <errno.h>
#include <math.h>
#include <poll.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>

typedef int (*softarm_step_fn)(void *cycle, int flags, double t);

enum { FC_MAX_STREAMS = 9 };                  /* 8 banks (protocol.MAX_BANKS) + gripper */
enum { FC_UDP = 1, FC_SOCKETCAN = 2 };        /* how frames meet the bus */
enum { CHANNELS = 6, COUNTER_MASK = 0x0F, VENT_FLAG = 0x10, XOR_OUT = 0xFF };

/* One setpoint stream: its wire buffer, where its 8 data bytes are, its CRC data-ID seed, the
 * channels it carries and the alive counter its next frame carries. */
typedef struct {
  uint8_t *buf;
  long long len, data, seed, start, count, counter;
  long long err; /* out: 0 sent, errno of a failed send, -1 a short send */
} fc_stream;

typedef struct {
  long long kind, fd;
  uint8_t dest[128]; /* udp: the sockaddr sendto uses */
  long long dest_len;
  double limit_bar, scale_bar;
  long long limit_raw, n_banks;
  fc_stream s[FC_MAX_STREAMS]; /* the banks, then the gripper */
  long long grip_every, grip_wait, grip_burst;
  double grip_sent;        /* the gripper value of its last frame sent (NaN: none) */
  long long node_vented;   /* the latest feedback's Vented flag */
  long long sent_ok;       /* frames sent since the interpreter last counted them */
  uint8_t crc[256];        /* drivers/crc8.py's table (CRC-8/AUTOSAR) */
} fc_tx;

/* One of the node's streams the driver expects: a bank's feedback, the gripper's feedback or
 * the status heartbeat, and the record of such a frame (udp: every byte but the timestamp's
 * 8 and the data's 8 is fixed, drivers/frame_io.py UdpMulticastIO.expect). */
typedef struct {
  long long can_id, kind, seed, bank, start, count, last_counter;
  const uint8_t *record; /* udp: the record with zeros in the timestamp and the data */
  long long record_len, stamp_at, data_at;
} fc_rx_stream;

enum { FC_MAX_RX = 10 };
enum { RX_FEEDBACK = 0, RX_GRIPPER = 1, RX_STATUS = 2 }; /* valve_driver.py's kinds */

typedef struct {
  long long n;
  fc_rx_stream s[FC_MAX_RX];
  double *measured_bar;        /* the driver's array, written in place */
  double measured_gripper_bar; /* in/out */
  double scale_bar;
  long long feedback_ns[8];    /* in/out, per bank; -1 none yet */
  long long n_banks;
  long long heartbeat_ns;      /* in/out */
  uint8_t status[8];           /* out: the latest valid NodeStatus frame's data */
  long long status_new;        /* out: one arrived since the interpreter last looked */
  long long n_states, n_reasons, version;
  long long rx_frames, feedback_frames, heartbeats, sequence_errors; /* counted here */
  long long max_frames;
  uint8_t buf[4096];
} fc_rx;

/* The mocap frame: the seqlock in the segment, ShmMocapSource's buffers, MocapInput's arrays
 * and counts, and what ConfigurationEstimator.add_sample keeps (core.py, mocap_input.py,
 * estimator.py). */
enum { FC_MAX_BODIES = 16 };
typedef struct {
  const uint8_t *frame;            /* the seqlock's frame in the segment */
  long long frame_len, retries;
  uint8_t *scratch, *good;         /* ShmMocapSource's copies (its arrays, written in place) */
  long long off_pos, off_quat, off_t, off_seq, off_rx, nb;
  long long torn;                  /* in/out */
  double *pos, *quat;              /* MocapInput's arrays (pos: the staging record's) */
  int64_t *t_ns, *seq, *rx;
  long long last_frame_t_ns, last_frame_rx_ns, frames, partial, identical; /* in/out */
  long long frozen_frames;         /* mocap_input.FROZEN_FRAMES */
  uint8_t prev_pose[FC_MAX_BODIES * 7 * 8];
  long long prev_len;              /* in/out: 0 before a first frame */
  double *est_quat, *est_tip_w;    /* the estimator's inputs */
  long long tip_samples, last_source_ns; /* in/out */
  double max_gap_s;
} fc_mocap;

typedef struct {
  softarm_step_fn step;
  void *step_arg;
  fc_tx *tx;
  fc_rx *rx;
  fc_mocap *mocap;
  const int64_t *cmd_head, *cmd_tail; /* the command ring's cells */
  const int64_t *mocap_seq;           /* the mocap seqlock's sequence */
  long long mocap_last_seq;           /* the sequence of the frame the loop holds */
  long long ok;                       /* the interpreter found the loop fit for this path */
  long long state, grace_cycle;       /* RUNNING: the node's Vented flag faults after it */
  double stale_s, heartbeat_s, tol_bar;
  long long t0_ns;
  double duration_s;
  long long est_samples, t_uv, t_tip; /* -1: nothing fused yet */
  double *est_ctl;                    /* the estimator's control inputs */
  long long est_at;                   /* in/out: the instant of its last evaluation */
  long long est_pending, est_held;    /* in/out: a sample waits; that evaluation held phi */
  const double *p_cmd, *zero;
  const double *worst;
  long long tracking_bad;             /* nonzero: a good cycle resets the count (FC_TRACK_RESET) */
  long long live;                     /* out: the structs hold newer state than the loop */
  long long took_frame;               /* out: this call gave a new mocap frame to the estimator */
  long long cycles;                   /* out: cycles made here */
} fc_cycle;

enum { IDLE = 1, ARMED = 2, RUNNING = 3, FAULT = 4, ESTOP = 5 };          /* states.py */
enum { TIP = 1, RUN = 2, ESTIMATE = 8, LAW = 16, COMMITTED = 1 };          /* cycle_step */
enum { C_MODE_UV, C_DT_UV, C_MODE_TIP, C_DT_TIP, C_PRED_UV, C_PRED_TIP, C_HOLD }; /* estimator */
enum { FC_SLOW = 0, FC_DONE = 1, FC_TX_FAILED = 2, FC_NONFINITE = 4, FC_TRACK_BAD = 8,
       FC_TRACK_RESET = 16, FC_CHANGED = 64, FC_ANSWERED = 128 };
enum { KEEP = 0, FUSE = 1, RESTART = 2 }; /* filter.py's modes */

/* SetpointEncoder.encode_into: NaN, inf, negative and -0.0 -> 0; at or above the limit -> the
 * limit; else the nearest raw step (ties to even, as Python's round), never above the limit. */
static void encode(const fc_tx *tx, fc_stream *s, const double *values, int vent) {
  uint8_t *d = s->buf + s->data;
  unsigned crc = (unsigned)s->seed;
  for (long long i = 0; i < CHANNELS; i++) {
    long long raw = 0;
    if (i < s->count) {
      double p = values[s->start + i];
      if (p > 0.0 && p < INFINITY) {
        if (p >= tx->limit_bar) {
          raw = tx->limit_raw;
        } else {
          raw = (long long)nearbyint(p / tx->scale_bar);
          if (raw > tx->limit_raw) raw = tx->limit_raw;
        }
      }
    }
    d[i] = (uint8_t)raw;
    crc = tx->crc[crc ^ (unsigned)raw];
  }
  unsigned b6 = (unsigned)(s->counter & COUNTER_MASK) | (vent ? VENT_FLAG : 0);
  d[6] = (uint8_t)b6;
  d[7] = (uint8_t)(tx->crc[crc ^ b6] ^ XOR_OUT);
}

static int send_one(fc_tx *tx, fc_stream *s) {
  long r;
  if (tx->kind == FC_UDP)
    r = (long)sendto((int)tx->fd, s->buf, (size_t)s->len, MSG_DONTWAIT | MSG_NOSIGNAL,
                     (const struct sockaddr *)tx->dest, (socklen_t)tx->dest_len);
  else
    r = (long)send((int)tx->fd, s->buf, (size_t)s->len, MSG_DONTWAIT | MSG_NOSIGNAL);
  if (r < 0 || (tx->kind == FC_SOCKETCAN && r != s->len)) {
    s->err = r < 0 ? errno : -1;
    return 0;
  }
  s->err = 0;
  tx->sent_ok++;
  s->counter = (s->counter + 1) & COUNTER_MASK;
  return 1;
}

/* ValveDriver.write(values, gripper_bar): one frame per bank, and the gripper frame when it
 * is due (docs/protocol.md, host rules). Returns whether every send succeeded. */
int softarm_tx_write(fc_tx *tx, const double *values, double gripper_bar) {
  fc_stream *g = &tx->s[tx->n_banks];
  /* NaN is never equal to itself: a NaN gripper setpoint (sent as 0) goes out every write. */
  int grip = tx->grip_wait <= 0 || tx->grip_burst > 0 || tx->node_vented ||
             !(gripper_bar == tx->grip_sent);
  for (long long b = 0; b < tx->n_banks; b++) encode(tx, &tx->s[b], values, 0);
  if (grip) encode(tx, g, &gripper_bar, 0);
  int ok = 1;
  for (long long b = 0; b < tx->n_banks; b++) ok &= send_one(tx, &tx->s[b]);
  g->err = 0;
  if (!grip) {
    tx->grip_wait--;
  } else if (send_one(tx, g)) {
    tx->grip_wait = tx->grip_every - 1;
    tx->grip_sent = gripper_bar;
    if (tx->grip_burst > 0) tx->grip_burst--;
  } else {
    ok = 0;
  }
  return ok;
}

static int crc_ok(const uint8_t *table, const uint8_t *d, long long seed) {
  unsigned c = (unsigned)seed;
  for (int i = 0; i < 7; i++) c = table[c ^ d[i]];
  return (uint8_t)(c ^ XOR_OUT) == d[7];
}

/* The stream whose frame this datagram is, and where its data is; NULL for any other (the
 * interpreter reads those). */
static fc_rx_stream *match(fc_rx *rx, long long kind, long long n, const uint8_t **data) {
  const uint8_t *b = rx->buf;
  for (long long i = 0; i < rx->n; i++) {
    fc_rx_stream *s = &rx->s[i];
    if (kind == FC_SOCKETCAN) {
      uint32_t id = (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 |
                    (uint32_t)b[3] << 24;
      if (n != 16 || id != (uint32_t)s->can_id || b[4] != 8) continue;
      *data = b + 8;
      return s;
    }
    if (n != s->record_len) continue;
    long long a = s->stamp_at, d = s->data_at;
    if (memcmp(b, s->record, (size_t)a) || memcmp(b + a + 8, s->record + a + 8, (size_t)(d - a - 8)) ||
        memcmp(b + d + 8, s->record + d + 8, (size_t)(n - d - 8)))
      continue;
    *data = b + d;
    return s;
  }
  return NULL;
}

/* Whether ValveDriver._handle takes this frame without a complaint (its CRC and fields
 * good); any other the interpreter reads and counts. */
static int good(const fc_cycle *c, const fc_rx_stream *s, const uint8_t *d) {
  const fc_rx *rx = c->rx;
  if (!crc_ok(c->tx->crc, d, s->seed)) return 0;
  return s->kind != RX_STATUS || ((d[0] & 0x0F) < rx->n_states && (d[0] >> 4) < rx->n_reasons &&
                                  (d[6] >> 4) == rx->version);
}

/* ValveDriver._handle of a good frame. */
static void take(fc_cycle *c, fc_rx_stream *s, const uint8_t *d, long long now) {
  fc_rx *rx = c->rx;
  if (s->kind == RX_STATUS) {
    memcpy(rx->status, d, 8);
    rx->status_new = 1;
    rx->heartbeat_ns = now;
    rx->heartbeats++;
  } else if (s->kind == RX_FEEDBACK) {
    for (long long i = 0; i < s->count; i++)
      rx->measured_bar[s->start + i] = d[i] == 255 ? NAN : d[i] * rx->scale_bar;
    rx->feedback_ns[s->bank] = now;
    c->tx->node_vented = (d[6] & VENT_FLAG) != 0;
    rx->feedback_frames++;
  } else {
    rx->measured_gripper_bar = d[0] == 255 ? NAN : d[0] * rx->scale_bar;
    rx->feedback_frames++;
  }
  rx->rx_frames++;
  long long counter = d[6] & COUNTER_MASK, last = s->last_counter;
  if (last >= 0 && counter != ((last + 1) & COUNTER_MASK)) rx->sequence_errors++;
  s->last_counter = counter;
}

/* ValveDriver.poll for the frames it takes: 1 when the queue is empty, 0 when a frame waits
 * that only the interpreter reads (left in the queue), on an error, or after max_frames (the
 * interpreter's poll counts a backlog). *took counts the frames taken. */
static int drain(fc_cycle *c, long long now, long long *took) {
  fc_rx *rx = c->rx;
  int fd = (int)c->tx->fd;
  for (long long k = 0; k < rx->max_frames; k++) {
    long n = (long)recv(fd, rx->buf, sizeof rx->buf, MSG_PEEK | MSG_DONTWAIT);
    if (n < 0) return errno == EAGAIN || errno == EWOULDBLOCK;
    const uint8_t *d = NULL;
    fc_rx_stream *s = match(rx, c->tx->kind, n, &d);
    if (s == NULL || !good(c, s, d)) return 0;
    if (recv(fd, rx->buf, sizeof rx->buf, MSG_DONTWAIT) != n) return 0;
    take(c, s, d, now);
    (*took)++;
  }
  return 0;
}

/* Seqlock._consistent: the frame into scratch until the same even sequence was seen before
 * and after; that sequence, or -1. */
static long long read_frame(fc_cycle *c) {
  fc_mocap *m = c->mocap;
  for (long long k = 0; k < m->retries; k++) {
    long long s1 = __atomic_load_n(c->mocap_seq, __ATOMIC_ACQUIRE);
    if (s1 & 1) continue;
    memcpy(m->scratch, m->frame, (size_t)m->frame_len);
    __atomic_thread_fence(__ATOMIC_ACQUIRE);
    if (__atomic_load_n(c->mocap_seq, __ATOMIC_RELAXED) == s1) return s1;
  }
  return -1;
}

static void filter_mode(long long t, long long last, double max_gap, double *mode, double *dt) {
  *dt = 0.0;
  if (last < 0) { *mode = RESTART; return; }
  double d = (double)(t - last) * 1e-9;
  if (d <= 0) { *mode = KEEP; return; }
  if (d > max_gap) { *mode = RESTART; return; }
  *mode = FUSE;
  *dt = d;
}

/* ShmMocapSource.read_into, MocapInput.read and (for a new complete frame) the estimator's
 * add_sample: whether a new frame went to the estimator. */
static int read_mocap(fc_cycle *c) {
  fc_mocap *m = c->mocap;
  long long got = read_frame(c);
  if (got >= 0) {
    c->mocap_last_seq = got;
    memcpy(m->good, m->scratch, (size_t)m->frame_len);
  } else {
    m->torn++;
  }
  long long nb = m->nb;
  memcpy(m->pos, m->good + m->off_pos, (size_t)nb * 3 * 8);
  memcpy(m->quat, m->good + m->off_quat, (size_t)nb * 4 * 8);
  memcpy(m->t_ns, m->good + m->off_t, (size_t)nb * 8);
  memcpy(m->seq, m->good + m->off_seq, (size_t)nb * 8);
  memcpy(m->rx, m->good + m->off_rx, (size_t)nb * 8);
  long long t = m->t_ns[0], lo = m->t_ns[0], hi = m->t_ns[0], seq_min = m->seq[0];
  long long rx_max = m->rx[0];
  for (long long b = 1; b < nb; b++) {
    if (m->t_ns[b] < lo) lo = m->t_ns[b];
    if (m->t_ns[b] > hi) hi = m->t_ns[b];
    if (m->seq[b] < seq_min) seq_min = m->seq[b];
    if (m->rx[b] > rx_max) rx_max = m->rx[b];
  }
  if (t <= m->last_frame_t_ns || seq_min < 0) return 0;
  if (lo != hi) {
    if (lo > m->last_frame_t_ns) m->partial++;
    return 0;
  }
  m->last_frame_t_ns = t;
  m->last_frame_rx_ns = rx_max;
  m->frames++;
  size_t pose_len = (size_t)nb * 7 * 8;
  uint8_t pose[FC_MAX_BODIES * 7 * 8];
  memcpy(pose, m->pos, (size_t)nb * 3 * 8);
  memcpy(pose + nb * 3 * 8, m->quat, (size_t)nb * 4 * 8);
  int same = m->prev_len == (long long)pose_len && !memcmp(pose, m->prev_pose, pose_len);
  m->identical = same ? m->identical + 1 : 0;
  memcpy(m->prev_pose, pose, pose_len);
  m->prev_len = (long long)pose_len;
  /* add_sample(quat, t, pos) with nothing pending */
  double *ctl = c->est_ctl;
  filter_mode(t, c->t_uv, m->max_gap_s, &ctl[C_MODE_UV], &ctl[C_DT_UV]);
  if (ctl[C_MODE_UV] != KEEP) {
    memcpy(m->est_quat, m->quat, (size_t)nb * 4 * 8);
    c->t_uv = t;
  }
  c->est_samples++;
  m->last_source_ns = t;
  filter_mode(t, c->t_tip, m->max_gap_s, &ctl[C_MODE_TIP], &ctl[C_DT_TIP]);
  if (ctl[C_MODE_TIP] != KEEP) {
    memcpy(m->est_tip_w, m->pos + (nb - 1) * 3, 3 * 8);
    c->t_tip = t;
  }
  m->tip_samples++;
  c->est_pending = 1;
  return 1;
}

static double age_s(long long now, long long then) {
  return then < 0 ? INFINITY : (double)(now - then) * 1e-9;
}

/* The cycle at now (monotonic) and wall (CLOCK_REALTIME, the mocap's clock), the loop's
 * cycle counter `cycle`: FC_SLOW (with FC_CHANGED if it read frames first: the interpreter
 * goes on from there), or FC_DONE with the bits of what the interpreter still has to report
 * (a failed send, a non-finite law output, tracking). */
static int cycle_body(fc_cycle *c, long long now, long long wall, long long cycle) {
  if (!c->ok || *c->cmd_tail < *c->cmd_head) return FC_SLOW;
  int changed = 0;
  struct pollfd pfd = {(int)c->tx->fd, POLLIN, 0};
  int ready = poll(&pfd, 1, 0);
  if (ready != 0) {
    if (ready < 0 || pfd.revents != POLLIN) return FC_SLOW; /* an error: the interpreter's */
    long long took = 0;
    int empty = drain(c, now, &took);
    changed = took ? FC_CHANGED : 0;
    if (!empty) return FC_SLOW | changed; /* the interpreter's poll reads on */
  }
  if (*c->mocap_seq != c->mocap_last_seq) {
    /* A sample still waiting (only after a cycle that raised midway): add_sample would
     * evaluate it first, which the interpreter's cycle does. */
    if (c->est_pending) return FC_SLOW | changed;
    c->took_frame = read_mocap(c);
    changed = FC_CHANGED;
  }
  long long st = c->state;
  double t = 0.0;
  if (st == ARMED || st == RUNNING) {
    const fc_mocap *m = c->mocap;
    if (age_s(now, m->frames ? m->last_frame_rx_ns : -1) > c->stale_s ||
        m->identical >= m->frozen_frames)
      return FC_SLOW | changed;
    if (age_s(now, c->rx->heartbeat_ns) > c->heartbeat_s) return FC_SLOW | changed;
    long long oldest = c->rx->feedback_ns[0];
    for (long long b = 1; b < c->rx->n_banks; b++)
      if (c->rx->feedback_ns[b] < oldest) oldest = c->rx->feedback_ns[b];
    if (!(age_s(now, oldest) <= c->heartbeat_s)) return FC_SLOW | changed;
    if (st == RUNNING && c->tx->node_vented && cycle > c->grace_cycle) return FC_SLOW | changed;
    if (st == RUNNING) {
      t = (double)(now - c->t0_ns) * 1e-9;
      if (t > c->duration_s) return FC_SLOW | changed;
    }
  } else if (st != IDLE && st != FAULT && st != ESTOP) {
    return FC_SLOW | changed;
  }
  /* From here on the cycle is made: ConfigurationEstimator.prepare. */
  int flags = TIP;
  if (c->est_samples > 0 && (c->est_pending || wall != c->est_at || !c->est_held)) {
    double *ctl = c->est_ctl;
    if (!c->est_pending) ctl[C_MODE_UV] = ctl[C_MODE_TIP] = 0.0; /* KEEP: nothing new */
    ctl[C_HOLD] = 1.0;
    ctl[C_PRED_UV] = c->t_uv < 0 ? 0.0 : fmax(0.0, (double)(wall - c->t_uv) * 1e-9);
    ctl[C_PRED_TIP] = c->t_tip < 0 ? 0.0 : fmax(0.0, (double)(wall - c->t_tip) * 1e-9);
    c->est_at = wall;
    c->est_pending = 0;
    c->est_held = 1;
    flags |= ESTIMATE;
  }
  if (st != RUNNING) {
    c->step(c->step_arg, flags, 0.0);
    return softarm_tx_write(c->tx, c->zero, 0.0) ? FC_DONE : FC_DONE | FC_TX_FAILED;
  }
  if (!(c->step(c->step_arg, flags | RUN | LAW, t) & COMMITTED))
    return FC_DONE | FC_NONFINITE; /* nothing sent: the interpreter faults and vents */
  int rc = softarm_tx_write(c->tx, c->p_cmd, 0.0) ? FC_DONE : FC_DONE | FC_TX_FAILED;
  if (!(c->worst[0] <= c->tol_bar)) return rc | FC_TRACK_BAD;
  if (c->tracking_bad) {
    c->tracking_bad = 0;
    rc |= FC_TRACK_RESET;
  }
  return rc;
}

int softarm_fast_cycle(fc_cycle *c, long long now, long long wall, long long cycle) {
  c->took_frame = 0;
  int rc = cycle_body(c, now, wall, cycle);
  if (c->took_frame) rc |= FC_ANSWERED; /* the interpreter notes its latencies after the send */
  if (rc & (FC_DONE | FC_CHANGED)) c->live = 1;
  if (rc & FC_DONE) c->cycles++;
  return rc;
}

/* The structs' sizes, which fast_cycle.py's ctypes mirrors must match. */
void softarm_fast_cycle_sizes(long long out[4]) {
  out[0] = (long long)sizeof(fc_cycle);
  out[1] = (long long)sizeof(fc_tx);
  out[2] = (long long)sizeof(fc_rx);
  out[3] = (long long)sizeof(fc_mocap);
}
