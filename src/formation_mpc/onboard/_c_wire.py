"""C text of the exported vehicle module, part 2: decoder, parameter filter and the step.

Mirrors :func:`formation_mpc.onboard.messages.decode` (same checks in the same order),
:class:`formation_mpc.onboard.filter.ParameterFilter` and
:meth:`formation_mpc.runtime.vehicle_node.VehicleNode.step` without the plant.
"""

from __future__ import annotations

WIRE = """\
/* ---- wire format (onboard.messages): little-endian, CRC-32 of zlib ---- */
static const unsigned long CRC_TABLE[256] = {${CRC_TABLE}};

static unsigned long fm_crc32(const unsigned char *b, unsigned long n)
{
    unsigned long crc = 0xFFFFFFFFUL, i;
    for (i = 0; i < n; ++i) crc = CRC_TABLE[(crc ^ b[i]) & 0xFFUL] ^ (crc >> 8);
    return (crc ^ 0xFFFFFFFFUL) & 0xFFFFFFFFUL;
}

static fmpc_u64 fm_u64(const unsigned char *b)
{
    fmpc_u64 v = 0;
    int i;
    for (i = 7; i >= 0; --i) v = (v << 8) | (fmpc_u64)b[i];
    return v;
}

static unsigned long fm_u32(const unsigned char *b)
{
    return (unsigned long)b[0] | ((unsigned long)b[1] << 8) | ((unsigned long)b[2] << 16)
        | ((unsigned long)b[3] << 24);
}

/* float64 field: 1 if finite (and, in a float build, within the float range) */
static int fm_f64(const unsigned char *b, double *out)
{
    union { fmpc_u64 u; double d; } pun;
    pun.u = fm_u64(b);
    if (((pun.u >> 52) & 0x7FFU) == 0x7FFU) return 0;
    *out = pun.d;
    return ${RANGE_CHECK};
}

static int fm_reals(const unsigned char *b, int n, fmpc_real *out)
{
    int i;
    double d;
    for (i = 0; i < n; ++i) {
        if (!fm_f64(b + 8 * i, &d)) return 0;
        out[i] = (fmpc_real)d;
    }
    return 1;
}

static int fm_zero(const unsigned char *b, int n)
{
    int i;
    for (i = 0; i < n; ++i)
        if (b[i]) return 0;
    return 1;
}

/* messages._check_frame: length, magic, version, kind, CRC; returns the kind or an error */
static int fm_frame(const unsigned char *b, unsigned long n)
{
    unsigned long need;
    int kind;
    if (n < 36UL) return FMPC_E_LENGTH;
    if (b[0] != 'F' || b[1] != 'M' || b[2] != 'P' || b[3] != 'C') return FMPC_E_MAGIC;
    if (b[4] != 1 || b[5] != 0) return FMPC_E_VERSION;
    kind = b[6];
    if (kind != 1 && kind != 2) return FMPC_E_KIND;
    need = kind == 1 ? (unsigned long)FMPC_PARAM_SIZE : (unsigned long)FMPC_STATE_SIZE;
    if (n != need) return FMPC_E_LENGTH;
    if (fm_u32(b + n - 4) != fm_crc32(b, n - 4)) return FMPC_E_CRC;
    return kind;
}

/* ParameterMessage's checks in its order (after the frame) */
static int fm_params_body(const unsigned char *b, fmpc_params *m)
{
    int flags = b[7];
    long target;
    if (!fm_zero(b + 37, 3)) return FMPC_E_PADDING;
    m->epoch = fm_u64(b + 8);
    m->seq = fm_u64(b + 16);
    if (!fm_f64(b + 24, &m->send_time)) return FMPC_E_SEND_TIME;
    if (!fm_f64(b + 40, &m->sample_time)) return FMPC_E_SAMPLE_TIME;
    if (!fm_reals(b + 48, 8, m->matrix)) return FMPC_E_MATRIX;
    if (!fm_reals(b + 112, 3, m->state)) return FMPC_E_STATE;
    m->mode = b[36];
    if (m->mode >= 4) return FMPC_E_MODE;
    target = (long)fm_u32(b + 32);
    if (b[35] & 0x80U) target = -1L - (long)(~fm_u32(b + 32) & 0xFFFFFFFFUL);
    if (target < -1) return FMPC_E_TARGET;
    m->target = (int)target;
    if (flags & ~0x0E) return FMPC_E_FLAGS;
    if (((flags & 4) != 0) != (target >= 0)) return FMPC_E_FLAGS;
    if ((flags & 8) && !(flags & 4)) return FMPC_E_FLAGS;
    m->flags = flags;
    return 0;
}

/* StateMessage's checks in its order (after the frame) */
static int fm_state_body(const unsigned char *b, fmpc_vstate *m)
{
    if (!fm_zero(b + 36, 4) || !fm_zero(b + 72, 4)) return FMPC_E_PADDING;
    m->epoch = fm_u64(b + 8);
    m->seq = fm_u64(b + 16);
    if (!fm_f64(b + 24, &m->send_time)) return FMPC_E_SEND_TIME;
    m->vehicle = fm_u32(b + 32);
    if (!fm_reals(b + 40, 3, m->pose)) return FMPC_E_POSE;
    if (!fm_f64(b + 64, &m->time)) return FMPC_E_TIME;
    if (b[7] & ~0x1F) return FMPC_E_FLAGS;
    m->flags = b[7];
    return 0;
}

/* messages.decode: the kind (1 parameters, 2 state) or the error of the first failed check */
int fmpc_decode(const unsigned char *b, unsigned long n, fmpc_params *p, fmpc_vstate *v)
{
    int kind = fm_frame(b, n), r;
    if (kind < 0) return kind;
    r = kind == 1 ? fm_params_body(b, p) : fm_state_body(b, v);
    return r < 0 ? r : kind;
}

/* messages.decode_parameters: 0 or the error (a valid state message: FMPC_E_KIND) */
int fmpc_decode_params(const unsigned char *b, unsigned long n, fmpc_params *m)
{
    fmpc_vstate other;
    int r = fmpc_decode(b, n, m, &other);
    return r == 1 ? 0 : (r == 2 ? FMPC_E_KIND : r);
}

/* messages.decode_state: 0 or the error (a valid parameter message: FMPC_E_KIND) */
int fmpc_decode_state(const unsigned char *b, unsigned long n, fmpc_vstate *m)
{
    fmpc_params other;
    int r = fmpc_decode(b, n, &other, m);
    return r == 2 ? 0 : (r == 1 ? FMPC_E_KIND : r);
}

/* ---- parameter filter (onboard.filter.ParameterFilter) ---- */
static int fm_judge(const fmpc_state *s, const fmpc_params *m, double now)
{
    double age = now - m->send_time;
    if (m->target >= 0 && m->target != INDEX) return FMPC_OTHER_TARGET;
    if (age > MAX_AGE) return FMPC_TOO_OLD;
    if (age < -MAX_AGE) return FMPC_FROM_FUTURE;
${EXTRA_JUDGE}
    if (s->has_last && (m->epoch < s->last_epoch
                        || (m->epoch == s->last_epoch && m->seq <= s->last_seq)))
        return FMPC_NOT_NEWER;
${SEQ_JUDGE}
    return FMPC_ACCEPTED;
}

int fmpc_offer(fmpc_state *s, const fmpc_params *m, double now)
{
    int reason = fm_judge(s, m, now);
    if (reason == FMPC_ACCEPTED) {
        s->has_last = 1;
        s->last_epoch = m->epoch;
        s->last_seq = m->seq;
        s->last_time = now;
        if (m->target < 0) { s->broadcast = *m; s->has_broadcast = 1; }
        else { s->own = *m; s->has_own = 1; }
        s->accepted += 1;
    } else {
        s->rejected += 1;
    }
    return reason;
}

/* ParameterFilter.current: the message in force, or 0 (safe mode) */
static const fmpc_params *fm_current(fmpc_state *s, double now)
{
    const fmpc_params *m = s->has_broadcast ? &s->broadcast : 0;
    if (s->has_own && (m == 0 || s->own.sample_time >= m->sample_time)) m = &s->own;
    if (m == 0) { s->reason = 1; return 0; }
    if (now - m->send_time > HOLD_TIME) { s->reason = 2; return 0; }
    s->reason = 0;
    return m;
}

/* ---- the vehicle step (runtime.vehicle_node.VehicleNode.step without the plant) ---- */
static void fm_stand_still(fmpc_state *s)
{
    s->traj[0] = s->traj[1] = s->form[0] = s->form[1] = FM_C(0.0);
    s->traj_stop_at = -FM_INF;
    s->has_plan = 0;
}

static int fm_same_msg(const fmpc_params *a, const fmpc_params *b)
{
    return a->epoch == b->epoch && a->seq == b->seq;
}

/* VehicleNode._set_period: period p of m (propagated from the plan's period when it can) */
static int fm_set_period(fmpc_state *s, const fmpc_params *m, long p, double shift)
{
    int dock = (m->flags & 4) != 0;
    if (s->has_plan && fm_same_msg(&s->plan, m) && p >= s->plan_period) {
        long k;
        fmpc_real x[3], u[2];
        for (k = s->plan_period; k < p; ++k) {
            x[0] = s->period_state[0]; x[1] = s->period_state[1]; x[2] = s->period_state[2];
            fmpc_corner(m->matrix, x, dock, u);
            fm_held(x, u, dock, s->period_state);
            s->period_state[2] = fm_hwrap(s->period_state[2]);
        }
        fmpc_corner(m->matrix, s->period_state, dock, s->traj);
        s->stop_after = fm_stop(s->period_state, s->traj, DELTA, dock, &s->stop_after)
            ? s->stop_after : DELTA;
    } else if (fmpc_propagate(m->matrix, m->state, p, dock, s->period_state, s->traj,
                              &s->stop_after) != 0) {
        return -1;
    }
    s->period_start = m->sample_time + shift + (double)p * DELTA_D;
    s->traj_stop_at = s->period_start + (double)s->stop_after;
    s->plan = *m;
    s->plan_period = p;
    s->plan_shift = shift;
    s->has_plan = 1;
    return 0;
}

/* VehicleNode._trajectory: the period of `now`; the reference's world pose in ref */
static int fm_trajectory(fmpc_state *s, const fmpc_params *m, double now, fmpc_real ref[3])
{
    /* a docking message received within its first period: its periods start at the receipt
       (VehicleNode._trajectory: a corner shorter than the latency is applied whole) */
    int same = s->has_plan && fm_same_msg(&s->plan, m);
    double late = now - m->sample_time;
    double shift = same ? s->plan_shift
                        : (((m->flags & 4) != 0 && late > 0.0 && late < DELTA_D) ? late : 0.0);
    double q = floor((now - m->sample_time - shift) / DELTA_D + FM_EPS), el, dt;
    long p;
    fmpc_real g[3], u[2];
    if (q > (double)FMPC_MAX_PERIODS) return -1;
    p = q > 0.0 ? (long)q : 0L;
    if (!(same && s->plan_period == p))
        if (fm_set_period(s, m, p, shift) != 0) return -1;
    el = now - s->period_start; /* controller.reference_at, then to_world_frame */
    dt = el > 0.0 ? el : 0.0;
    if ((double)s->stop_after < dt) dt = (double)s->stop_after;
    u[0] = s->traj[0];
    u[1] = s->traj[1];
    fm_arc(s->period_state, u, (fmpc_real)dt, g);
    ref[0] = GOAL[0] + GOAL_COS * g[0] - GOAL_SIN * g[1];
    ref[1] = GOAL[1] + GOAL_SIN * g[0] + GOAL_COS * g[1];
    ref[2] = g[2] + GOAL[2];
    return 0;
}

/* onboard.modes.reference_modes of the corner held now */
static int fm_mode(const fmpc_real u[2])
{
    fmpc_real v = u[0] + u[1], w = u[0] - u[1];
    if (v > (fmpc_real)FM_EPS) return 0;
    if (v < -(fmpc_real)FM_EPS) return 1;
    if (FM_FABS(w) > (fmpc_real)FM_EPS) return 2;
    return 3;
}

static int fm_formation_now(fmpc_state *s, const fmpc_real ref[3], const fmpc_real own[3],
                            double now)
{
    const fmpc_real *parent = ref;
    int mode, status;
    if (PARENT >= 0) {
        if (!s->has_parent || now - s->parent.time > STATE_TIMEOUT) {
            s->form[0] = s->form[1] = FM_C(0.0);
            s->no_parent += 1;
            return 0;
        }
        parent = s->parent.pose;
    }
    mode = now < s->traj_stop_at - FM_EPS ? fm_mode(s->traj) : 3;
    s->mode = mode;
    s->ref[0] = ref[0]; s->ref[1] = ref[1]; s->ref[2] = ref[2];
    status = fmpc_formation(mode, own, parent, ref, s->form);
    s->outside = status != 0;
    s->formation_evaluations += 1;
    s->outside_law += status != 0 ? 1UL : 0UL;
    return 1;
}

static int fm_finite(double x) { return x - x == 0.0; }

int fmpc_step(fmpc_state *s, const fmpc_inputs *in, double wheels[2])
{
    double now = in->now;
    const fmpc_params *m;
    fmpc_params msg;
    fmpc_vstate st;
    fmpc_real ref[3], total;
    int flags = 0, j;
    wheels[0] = wheels[1] = 0.0;
    if (!fm_finite(now) || !fm_finite((double)in->pose[0]) || !fm_finite((double)in->pose[1])
        || !fm_finite((double)in->pose[2]))
        return -1;
    /* _advance: the hold of the plan's message runs out -> stand still */
    if (s->has_plan && now > s->plan.send_time + HOLD_TIME) fm_stand_still(s);
    /* _read */
    if (in->params != 0) {
        s->last_gate[0] = fmpc_gate(s, 0, in->params, in->params_len, now, &msg, &st);
        if (s->last_gate[0] != 0) s->bad_messages += 1;
        else fmpc_offer(s, &msg, now);
    }
    if (PARENT >= 0 && in->parent != 0) {
        s->last_gate[1] = fmpc_gate(s, 1, in->parent, in->parent_len, now, &msg, &st);
        if (s->last_gate[1] != 0) s->bad_messages += 1;
        /* onboard.filter.judge_state: not ahead of the clock, not too old, newer than the last */
        else if (!(st.time > now + MAX_AGE) && !(now - st.time > STATE_TIMEOUT)
                 && (!s->has_parent || st.time > s->parent.time)) {
            s->parent = st;
            s->has_parent = 1;
        }
    }
    m = fm_current(s, now);
    if (m == 0) {
        fm_stand_still(s);
        flags |= FMPC_SAFE_MODE;
    } else if (m->flags & 4) { /* docking, or carried by a docking ancestor */
        msg = *m;
        if (fm_trajectory(s, &msg, now, ref) != 0) { fm_stand_still(s); return FMPC_SAFE_MODE; }
        s->form[0] = s->form[1] = FM_C(0.0);
        flags |= (msg.flags & 8) ? FMPC_CARRIED : FMPC_DOCKING;
    } else if (m->flags & 2) {
        /* stand still; PARKED only on the slot (VehicleNode.step: a vehicle restarted off its
           slot waits for the coordinator's docking message instead) */
        double dx = (double)in->pose[0] - SLOT0, dy = (double)in->pose[1] - SLOT1;
        fm_stand_still(s);
        if (sqrt(dx * dx + dy * dy) <= SLOT_TOL) flags |= FMPC_PARKED;
    } else {
        msg = *m;
        if (fm_trajectory(s, &msg, now, ref) != 0) { fm_stand_still(s); return FMPC_SAFE_MODE; }
        if (now >= s->next_formation - 1e-6 * H) {
            /* the formation instants jh are the multiples of h of the shared clock */
            if (!fm_formation_now(s, ref, in->pose, now)) flags |= FMPC_NO_PARENT;
            s->next_formation = (floor(now / H + 1e-6) + 1.0) * H;
        }
    }
    for (j = 0; j < 2; ++j) { /* combine_wheels: corner until its stop + formation, clip */
        fmpc_real corner = now < s->traj_stop_at - FM_EPS ? s->traj[j] : FM_C(0.0);
        total = corner + s->form[j];
        if (total < -LIMIT) total = -LIMIT;
        if (total > LIMIT) total = LIMIT;
        wheels[j] = (double)total;
    }
    return flags;
}
"""

BOUNDS = """\
/* filter.epoch_from_future: a sender's start (ms) more than MAX_AGE ahead of now */
static int fm_epoch_future(fmpc_u64 epoch, double now)
{
    return (double)epoch > 1000.0 * (now + MAX_AGE);
}

/* filter.seq_jumps: seq ahead of what can have been sent since the last accepted one of the
   same epoch (`same`, received at last_time) or since the epoch's start */
static int fm_seq_jumps(int same, fmpc_u64 seq, fmpc_u64 last_seq, double last_time,
                        fmpc_u64 epoch, double now)
{
    double ahead, since;
    if (same) {
        ahead = (double)(seq - last_seq);
        since = now - last_time;
    } else {
        ahead = (double)seq;
        since = now - 1e-3 * (double)epoch;
    }
    return ahead > SEQ_SLACK + MAX_SEQ_RATE * (since > 0.0 ? since : 0.0);
}
"""

EXTRA_JUDGE = """\
    {
        double lag = m->send_time - m->sample_time;
        if (lag > MAX_SAMPLE_LAG || lag < -MAX_AGE) return FMPC_SAMPLE_TIME;
        if (fm_epoch_future(m->epoch, now)) return FMPC_EPOCH_FUTURE;
    }"""

SEQ_JUDGE = """\
    if (fm_seq_jumps(s->has_last && m->epoch == s->last_epoch, m->seq, s->last_seq, s->last_time,
                     m->epoch, now))
        return FMPC_SEQ_JUMP;"""
