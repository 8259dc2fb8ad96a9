/* Test harness of a generated vehicle module (tests/test_onboard_c.py): records in, results out.
 * Host and qemu-user: argv[1] input file, argv[2] output file; Cortex-M (semihosting): the
 * compile-time FMPC_IN / FMPC_OUT. Build with -DFMPC_MODULE_H='"fmpc_<id>.h"'.
 * Records: 'S' step, 'P' propagate, 'F' formation, 'D' decode, 'K' keys (re-init), 'G' gate,
 * 'H' SHA-256 (streamed), 'M' HMAC-SHA256 (see tests/onboard_c/records.py for the layout).
 */
#include <stdio.h>
#include <string.h>
#include FMPC_MODULE_H

#ifdef FMPC_SYSTICK /* SysTick as a free-running counter (Cortex-M; QEMU -icount: 1 insn = 1 ns) */
#define SYST_CSR (*(volatile unsigned long *)0xE000E010UL)
#define SYST_RVR (*(volatile unsigned long *)0xE000E014UL)
#define SYST_CVR (*(volatile unsigned long *)0xE000E018UL)
static void tick_start(void) { SYST_RVR = 0xFFFFFFUL; SYST_CVR = 0; SYST_CSR = 5; }
static unsigned long tick_now(void) { return SYST_CVR & 0xFFFFFFUL; }
static unsigned long tick_diff(unsigned long a, unsigned long b) { return (a - b) & 0xFFFFFFUL; }
#else
static void tick_start(void) {}
static unsigned long tick_now(void) { return 0; }
static unsigned long tick_diff(unsigned long a, unsigned long b) { return a - b; }
#endif

static FILE *fin, *fout;
static fmpc_state state;
#define BUF 4400
static unsigned char pbuf[BUF], sbuf[BUF];

static int rd(void *p, size_t n) { return fread(p, 1, n, fin) == n; }
static void wr(const void *p, size_t n) { fwrite(p, 1, n, fout); }
static int rdreal(fmpc_real *x, int n)
{
    int i;
    double d;
    for (i = 0; i < n; ++i) {
        if (!rd(&d, 8)) return 0;
        x[i] = (fmpc_real)d;
    }
    return 1;
}
static void wrreal(const fmpc_real *x, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        double d = (double)x[i];
        wr(&d, 8);
    }
}

static int msg(unsigned char *buf, unsigned short *len)
{
    return rd(len, 2) && *len <= BUF && rd(buf, *len);
}

int main(int argc, char **argv)
{
    char kind;
#ifdef FMPC_IN
    (void)argc;
    (void)argv;
    fin = fopen(FMPC_IN, "rb");
    fout = fopen(FMPC_OUT, "wb");
#else
    if (argc < 3) return 2;
    fin = fopen(argv[1], "rb");
    fout = fopen(argv[2], "wb");
#endif
    if (!fin || !fout) return 3;
    fmpc_init(&state, 0);
    tick_start();
    while (rd(&kind, 1)) {
        if (kind == 'S') {
            fmpc_inputs in;
            unsigned short pl, sl;
            double wheels[2], t;
            int ret;
            unsigned long t0, t1, ticks;
            if (!rd(&in.now, 8) || !rdreal(in.pose, 3) || !msg(pbuf, &pl) || !msg(sbuf, &sl))
                return 4;
            in.params = pl ? pbuf : 0;
            in.params_len = pl;
            in.parent = sl ? sbuf : 0;
            in.parent_len = sl;
            t0 = tick_now();
            ret = fmpc_step(&state, &in, wheels);
            t1 = tick_now();
            ticks = tick_diff(t0, t1);
            wr(&ret, 4);
            wr(wheels, 16);
            wrreal(state.traj, 2);
            wrreal(state.form, 2);
            t = state.traj_stop_at;
            wr(&t, 8);
            wr(&ticks, 4);
#ifdef FMPC_DEBUG
            fprintf(stderr, "%.17g mode %d ref %.17g %.17g %.17g ps %.17g stop %.17g p %ld\n", in.now, state.mode, (double)state.ref[0], (double)state.ref[1], (double)state.ref[2], state.period_start, (double)state.stop_after, state.plan_period);
#endif
        } else if (kind == 'P') {
            fmpc_real a[8], x[3], out[3], corner[2], stop = 0;
            int periods, ret;
            unsigned char dock;
            if (!rdreal(a, 8) || !rdreal(x, 3) || !rd(&periods, 4) || !rd(&dock, 1)) return 4;
            ret = fmpc_propagate(a, x, periods, dock, out, corner, &stop);
            wr(&ret, 4);
            wrreal(out, 3);
            wrreal(corner, 2);
            wrreal(&stop, 1);
        } else if (kind == 'F') {
            fmpc_real own[3], parent[3], ref[3], wheels[2];
            unsigned char mode;
            int ret;
            if (!rd(&mode, 1) || !rdreal(own, 3) || !rdreal(parent, 3) || !rdreal(ref, 3)) return 4;
            ret = fmpc_formation(mode, own, parent, ref, wheels);
            wr(&ret, 4);
            wrreal(wheels, 2);
        } else if (kind == 'D') {
            unsigned short len;
            fmpc_params p;
            fmpc_vstate v;
            int ret;
            memset(&p, 0, sizeof p);
            memset(&v, 0, sizeof v);
            if (!msg(pbuf, &len)) return 4;
            ret = fmpc_decode(pbuf, len, &p, &v);
            wr(&ret, 4);
            if (ret == 1) {
                wr(&p.epoch, 8); wr(&p.seq, 8); wr(&p.send_time, 8); wr(&p.sample_time, 8);
                wrreal(p.matrix, 8); wrreal(p.state, 3);
                wr(&p.mode, 4); wr(&p.target, 4); wr(&p.flags, 4);
            } else if (ret == 2) {
                unsigned long veh = v.vehicle;
                wr(&v.epoch, 8); wr(&v.seq, 8); wr(&v.send_time, 8); wr(&v.time, 8);
                wrreal(v.pose, 3); wr(&veh, 4); wr(&v.flags, 4);
            }
        } else if (kind == 'K') { /* u8 keyed, u16 n, me, coordinator, parent, 2 x u16 len + key */
            static unsigned char kc[256], kp[256];
            unsigned char keyed;
            unsigned short ids[4], lc, lp;
            fmpc_keys k;
            if (!rd(&keyed, 1) || !rd(ids, 8) || !msg(kc, &lc) || !msg(kp, &lp)) return 4;
            k.n_identities = ids[0]; k.me = ids[1]; k.coordinator = ids[2]; k.parent = ids[3];
            k.coordinator_key = lc ? kc : 0; k.coordinator_key_len = lc;
            k.parent_key = lp ? kp : 0; k.parent_key_len = lp;
            fmpc_init(&state, keyed ? &k : 0);
        } else if (kind == 'G') { /* u8 channel, f64 now, message -> code, then as 'D' */
            unsigned char ch;
            double now;
            unsigned short len;
            fmpc_params p;
            fmpc_vstate v;
            int ret;
            memset(&p, 0, sizeof p);
            memset(&v, 0, sizeof v);
            if (!rd(&ch, 1) || !rd(&now, 8) || !msg(pbuf, &len)) return 4;
            ret = fmpc_gate(&state, ch, pbuf, len, now, &p, &v);
            wr(&ret, 4);
            if (ret == 0 && ch == 0) {
                wr(&p.epoch, 8); wr(&p.seq, 8); wr(&p.send_time, 8); wr(&p.sample_time, 8);
                wrreal(p.matrix, 8); wrreal(p.state, 3);
                wr(&p.mode, 4); wr(&p.target, 4); wr(&p.flags, 4);
            } else if (ret == 0) {
                unsigned long veh = v.vehicle;
                wr(&v.epoch, 8); wr(&v.seq, 8); wr(&v.send_time, 8); wr(&v.time, 8);
                wrreal(v.pose, 3); wr(&veh, 4); wr(&v.flags, 4);
            }
        } else if (kind == 'H') { /* u32 length, bytes (streamed) -> digest */
            fmpc_sha256_ctx c;
            unsigned char out[32];
            unsigned long n = 0, left;
            size_t take;
            if (!rd(&n, 4)) return 4;
            n &= 0xFFFFFFFFUL;
            fmpc_sha256_init(&c);
            for (left = n; left > 0; left -= take) {
                take = left < BUF ? left : BUF;
                if (!rd(pbuf, take)) return 4;
                fmpc_sha256_update(&c, pbuf, take);
            }
            fmpc_sha256_final(&c, out);
            wr(out, 32);
        } else if (kind == 'M') { /* key, message -> HMAC-SHA256 */
            unsigned short kl, ml;
            unsigned char out[32];
            if (!msg(sbuf, &kl) || !msg(pbuf, &ml)) return 4;
            fmpc_hmac_sha256(sbuf, kl, pbuf, ml, out);
            wr(out, 32);
        } else if (kind == 'V') { /* u8 channel, f64 now, message: fmpc_gate timed -> code, ticks */
            unsigned char ch;
            double now;
            unsigned short len;
            fmpc_params p;
            fmpc_vstate v;
            unsigned long t0, t1, ticks;
            int ret;
            if (!rd(&ch, 1) || !rd(&now, 8) || !msg(pbuf, &len)) return 4;
            t0 = tick_now();
            ret = fmpc_gate(&state, ch, pbuf, len, now, &p, &v);
            t1 = tick_now();
            ticks = tick_diff(t0, t1);
            wr(&ret, 4);
            wr(&ticks, 4);
        } else {
            return 5;
        }
    }
    fclose(fout);
    fclose(fin);
    return 0;
}
