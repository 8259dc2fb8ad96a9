"""C text of the exported vehicle module, part 3: SHA-256, HMAC-SHA256 and the receive gate.

SHA-256 is FIPS 180-4 §6.2 with 32-bit words held in ``unsigned long`` and masked (no
``<stdint.h>``, no libc); HMAC is RFC 2104 (keys longer than a block are hashed first). The
gate mirrors :class:`formation_mpc.runtime.gate.Gate` with
:meth:`formation_mpc.onboard.auth.KeyRing.open` for the two channels a vehicle reads (the
coordinator's parameters, its parent's state), same checks in the same order. The receive keys
arrive at :c:func:`fmpc_init` (never compiled in); only the HMAC's inner and outer chaining
values after the key block are kept, so a verification costs four compressions.
"""

from __future__ import annotations

SHA256 = """\
/* ---- SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104) ---- */
#define FM_M32 0xFFFFFFFFUL
#define FM_ROTR(x, n) ((((x) >> (n)) | ((x) << (32 - (n)))) & FM_M32)

static const unsigned long FM_K256[64] = {
    0x428a2f98UL, 0x71374491UL, 0xb5c0fbcfUL, 0xe9b5dba5UL, 0x3956c25bUL, 0x59f111f1UL,
    0x923f82a4UL, 0xab1c5ed5UL, 0xd807aa98UL, 0x12835b01UL, 0x243185beUL, 0x550c7dc3UL,
    0x72be5d74UL, 0x80deb1feUL, 0x9bdc06a7UL, 0xc19bf174UL, 0xe49b69c1UL, 0xefbe4786UL,
    0x0fc19dc6UL, 0x240ca1ccUL, 0x2de92c6fUL, 0x4a7484aaUL, 0x5cb0a9dcUL, 0x76f988daUL,
    0x983e5152UL, 0xa831c66dUL, 0xb00327c8UL, 0xbf597fc7UL, 0xc6e00bf3UL, 0xd5a79147UL,
    0x06ca6351UL, 0x14292967UL, 0x27b70a85UL, 0x2e1b2138UL, 0x4d2c6dfcUL, 0x53380d13UL,
    0x650a7354UL, 0x766a0abbUL, 0x81c2c92eUL, 0x92722c85UL, 0xa2bfe8a1UL, 0xa81a664bUL,
    0xc24b8b70UL, 0xc76c51a3UL, 0xd192e819UL, 0xd6990624UL, 0xf40e3585UL, 0x106aa070UL,
    0x19a4c116UL, 0x1e376c08UL, 0x2748774cUL, 0x34b0bcb5UL, 0x391c0cb3UL, 0x4ed8aa4aUL,
    0x5b9cca4fUL, 0x682e6ff3UL, 0x748f82eeUL, 0x78a5636fUL, 0x84c87814UL, 0x8cc70208UL,
    0x90befffaUL, 0xa4506cebUL, 0xbef9a3f7UL, 0xc67178f2UL};

static const unsigned long FM_H256[8] = {0x6a09e667UL, 0xbb67ae85UL, 0x3c6ef372UL,
    0xa54ff53aUL, 0x510e527fUL, 0x9b05688cUL, 0x1f83d9abUL, 0x5be0cd19UL};

/* §6.2.2: one 512-bit block into the chaining value h */
static void fm_compress(unsigned long h[8], const unsigned char *blk)
{
    unsigned long w[64], a, b, c, d, e, f, g, k, t1, t2;
    int t;
    for (t = 0; t < 16; ++t)
        w[t] = ((unsigned long)blk[4 * t] << 24) | ((unsigned long)blk[4 * t + 1] << 16)
            | ((unsigned long)blk[4 * t + 2] << 8) | (unsigned long)blk[4 * t + 3];
    for (t = 16; t < 64; ++t) {
        unsigned long s0 = FM_ROTR(w[t - 15], 7) ^ FM_ROTR(w[t - 15], 18) ^ (w[t - 15] >> 3);
        unsigned long s1 = FM_ROTR(w[t - 2], 17) ^ FM_ROTR(w[t - 2], 19) ^ (w[t - 2] >> 10);
        w[t] = (w[t - 16] + s0 + w[t - 7] + s1) & FM_M32;
    }
    a = h[0]; b = h[1]; c = h[2]; d = h[3]; e = h[4]; f = h[5]; g = h[6]; k = h[7];
    for (t = 0; t < 64; ++t) {
        t1 = (k + (FM_ROTR(e, 6) ^ FM_ROTR(e, 11) ^ FM_ROTR(e, 25)) + ((e & f) ^ (~e & g))
              + FM_K256[t] + w[t]) & FM_M32;
        t2 = ((FM_ROTR(a, 2) ^ FM_ROTR(a, 13) ^ FM_ROTR(a, 22)) + ((a & b) ^ (a & c) ^ (b & c)))
            & FM_M32;
        k = g; g = f; f = e; e = (d + t1) & FM_M32; d = c; c = b; b = a; a = (t1 + t2) & FM_M32;
    }
    h[0] = (h[0] + a) & FM_M32; h[1] = (h[1] + b) & FM_M32; h[2] = (h[2] + c) & FM_M32;
    h[3] = (h[3] + d) & FM_M32; h[4] = (h[4] + e) & FM_M32; h[5] = (h[5] + f) & FM_M32;
    h[6] = (h[6] + g) & FM_M32; h[7] = (h[7] + k) & FM_M32;
}

void fmpc_sha256_init(fmpc_sha256_ctx *c)
{
    int i;
    for (i = 0; i < 8; ++i) c->h[i] = FM_H256[i];
    c->used = 0;
    c->total = 0;
}

void fmpc_sha256_update(fmpc_sha256_ctx *c, const unsigned char *m, unsigned long n)
{
    unsigned long i;
    for (i = 0; i < n; ++i) {
        c->buf[c->used++] = m[i];
        if (c->used == 64) { fm_compress(c->h, c->buf); c->used = 0; }
    }
    c->total += (fmpc_u64)n;
}

/* §5.1.1 padding: 0x80, zeros, the 64-bit big-endian bit length */
void fmpc_sha256_final(fmpc_sha256_ctx *c, unsigned char out[32])
{
    fmpc_u64 bits = c->total * 8U;
    int i;
    c->buf[c->used++] = 0x80;
    if (c->used > 56) {
        while (c->used < 64) c->buf[c->used++] = 0;
        fm_compress(c->h, c->buf);
        c->used = 0;
    }
    while (c->used < 56) c->buf[c->used++] = 0;
    for (i = 0; i < 8; ++i) c->buf[56 + i] = (unsigned char)(bits >> (56 - 8 * i));
    fm_compress(c->h, c->buf);
    for (i = 0; i < 32; ++i) out[i] = (unsigned char)(c->h[i / 4] >> (24 - 8 * (i % 4)));
}

void fmpc_sha256(const unsigned char *m, unsigned long n, unsigned char out[32])
{
    fmpc_sha256_ctx c;
    fmpc_sha256_init(&c);
    fmpc_sha256_update(&c, m, n);
    fmpc_sha256_final(&c, out);
}

/* the chaining values after the blocks K ^ ipad (pre[0..7]) and K ^ opad (pre[8..15]) */
static void fm_hmac_key(const unsigned char *key, unsigned long klen, unsigned long pre[16])
{
    unsigned char k0[64], blk[64];
    int i, j;
    for (i = 0; i < 64; ++i) k0[i] = 0;
    if (klen > 64UL) fmpc_sha256(key, klen, k0);
    else for (i = 0; i < (int)klen; ++i) k0[i] = key[i];
    for (j = 0; j < 2; ++j) {
        for (i = 0; i < 8; ++i) pre[8 * j + i] = FM_H256[i];
        for (i = 0; i < 64; ++i) blk[i] = (unsigned char)(k0[i] ^ (j == 0 ? 0x36 : 0x5c));
        fm_compress(pre + 8 * j, blk);
    }
    for (i = 0; i < 64; ++i) k0[i] = blk[i] = 0;
}

static void fm_hmac_pre(const unsigned long pre[16], const unsigned char *m, unsigned long n,
                        unsigned char out[32])
{
    fmpc_sha256_ctx c;
    unsigned char inner[32];
    int i;
    for (i = 0; i < 8; ++i) c.h[i] = pre[i];
    c.used = 0;
    c.total = 64;
    fmpc_sha256_update(&c, m, n);
    fmpc_sha256_final(&c, inner);
    for (i = 0; i < 8; ++i) c.h[i] = pre[8 + i];
    c.used = 0;
    c.total = 64;
    fmpc_sha256_update(&c, inner, 32);
    fmpc_sha256_final(&c, out);
}

void fmpc_hmac_sha256(const unsigned char *key, unsigned long klen, const unsigned char *m,
                      unsigned long n, unsigned char out[32])
{
    unsigned long pre[16];
    fm_hmac_key(key, klen, pre);
    fm_hmac_pre(pre, m, n, out);
}

/* hmac.compare_digest: time independent of where the tags differ */
static int fm_tag_equal(const unsigned char *a, const unsigned char *b)
{
    unsigned int diff = 0;
    int i;
    for (i = 0; i < FMPC_TAG_SIZE; ++i) diff |= (unsigned int)(a[i] ^ b[i]);
    return diff == 0;
}
"""

GATE = """\
/* ---- the receive gate (runtime.gate.Gate, onboard.auth.KeyRing.open) ---- */
void fmpc_init(fmpc_state *s, const fmpc_keys *keys)
{
    unsigned char *p = (unsigned char *)s;
    unsigned long i;
    for (i = 0; i < (unsigned long)sizeof *s; ++i) p[i] = 0;
    s->traj_stop_at = -FM_INF;
    s->next_formation = -FM_INF;
    if (keys == 0) return;
    s->keyed = 1;
    s->n_identities = keys->n_identities;
    s->me = keys->me;
    s->sender[0] = keys->coordinator;
    s->sender[1] = keys->parent;
    if (keys->coordinator_key != 0) {
        fm_hmac_key(keys->coordinator_key, keys->coordinator_key_len, s->pre[0]);
        s->has_key[0] = 1;
    }
    if (PARENT >= 0 && keys->parent_key != 0) {
        fm_hmac_key(keys->parent_key, keys->parent_key_len, s->pre[1]);
        s->has_key[1] = 1;
    }
}

static unsigned long fm_u16(const unsigned char *b)
{
    return (unsigned long)b[0] | ((unsigned long)b[1] << 8);
}

/* KeyRing.open with the sender the channel's key expression allows: 0 or the reason */
static int fm_open(const fmpc_state *s, int ch, const unsigned char *b, unsigned long n,
                   unsigned long frame)
{
    unsigned long idx, tags, i;
    const unsigned char *t = b + frame;
    unsigned char mac[32];
    if (n < frame + 8UL) return FMPC_E_UNAUTHENTICATED;
    if (t[0] != 'F' || t[1] != 'M' || t[2] != 'A' || t[3] != 'C') return FMPC_E_UNAUTHENTICATED;
    idx = fm_u16(t + 4);
    tags = fm_u16(t + 6);
    if (tags > 1024UL || n != frame + 8UL + 18UL * tags) return FMPC_E_BAD_TRAILER;
    if (idx >= s->n_identities) return FMPC_E_UNKNOWN_SENDER;
    if (idx != s->sender[ch]) return FMPC_E_WRONG_SENDER;
    if (!s->has_key[ch]) return FMPC_E_UNKNOWN_SENDER;
    for (i = 0; i < tags; ++i) {
        const unsigned char *e = t + 8UL + 18UL * i;
        if (fm_u16(e) != s->me) continue;
        fm_hmac_pre(s->pre[ch], b, frame + 6UL, mac); /* frame || "FMAC" || sender */
        return fm_tag_equal(mac, e + 2) ? 0 : FMPC_E_BAD_MAC;
    }
    return FMPC_E_NO_TAG;
}

/* Gate.__call__ for channel 0 (formation/params) or 1 (the parent's state) received at `now`
   (s since the Unix epoch): 0 and the decoded message, or the reason (FMPC_E_*); with keys, the
   (epoch, seq) of an accepted message must be newer than the sender's last (replay) and
   plausible at `now` (filter.epoch_from_future, filter.seq_jumps), else it is not recorded */
int fmpc_gate(fmpc_state *s, int channel, const unsigned char *b, unsigned long n, double now,
              fmpc_params *p, fmpc_vstate *v)
{
    unsigned long frame = channel == 0 ? (unsigned long)FMPC_PARAM_SIZE
                                       : (unsigned long)FMPC_STATE_SIZE;
    fmpc_u64 epoch, seq;
    int r;
    if (channel != 0 && (channel != 1 || PARENT < 0)) return FMPC_E_WRONG_KEY;
    if (n > 4096UL) return FMPC_E_OVERSIZE;
    if (s->keyed) {
        r = fm_open(s, channel, b, n, frame);
        if (r != 0) return r;
        n = frame;
    }
    r = channel == 0 ? fmpc_decode_params(b, n, p) : fmpc_decode_state(b, n, v);
    if (r != 0) return r;
    if (channel == 1 && v->vehicle != (unsigned long)PARENT) return FMPC_E_WRONG_VEHICLE;
    if (s->keyed) {
        epoch = channel == 0 ? p->epoch : v->epoch;
        seq = channel == 0 ? p->seq : v->seq;
        if (s->gate_has[channel] && (epoch < s->gate_epoch[channel]
            || (epoch == s->gate_epoch[channel] && seq <= s->gate_seq[channel])))
            return FMPC_E_REPLAY;
        if (fm_epoch_future(epoch, now)) return FMPC_E_EPOCH_FUTURE;
        if (fm_seq_jumps(s->gate_has[channel] && epoch == s->gate_epoch[channel], seq,
                         s->gate_seq[channel], s->gate_time[channel], epoch, now))
            return FMPC_E_SEQ_JUMP;
        s->gate_has[channel] = 1;
        s->gate_epoch[channel] = epoch;
        s->gate_seq[channel] = seq;
        s->gate_time[channel] = now;
    }
    return 0;
}
"""
