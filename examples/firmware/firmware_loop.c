/* Example firmware loop (host build) around a generated vehicle module (docs/onboard-c.md).
 *
 * The loop a vehicle's microcontroller runs, with the radio replaced by a pipe: shim.py (the
 * bridge to the Zenoh runtime) writes one record per tick on stdin, the loop answers with the
 * wheels on stdout. Build (fmpc_<id>.h/.c from `formation-mpc onboard export-c`):
 *   gcc -std=c99 -pedantic -Wall -Wextra -Werror -O2 -DFMPC_MODULE_H='"fmpc_l2.h"' -I OUT \
 *       OUT/fmpc_l2.c firmware_loop.c -lm -o firmware
 * stdin, little-endian: once, the receive keys: u8 keyed, u16 n_identities, me, coordinator,
 * parent, u16 length + K[coordinator->me], u16 length + K[parent->me]; then per tick: f64 now,
 * 3 x f64 measured pose, u8 count + that many (u16 length + raw parameter message), u8 count +
 * that many (u16 length + the parent's raw state message), in arrival order. Every message goes
 * through the module's gate (HMAC tags) unchanged; all but the last of each are taken before
 * the step (fmpc_gate, then the filter / the newest parent state), the last by fmpc_step.
 * stdout per tick: i32 flags, 2 x f64 wheels, 2 x f64 corner, 2 x f64 formation wheels,
 * f64 the corner's stop time.
 */
#include <stdio.h>
#include FMPC_MODULE_H

#define BUF 4400

static int rd(void *p, size_t n) { return fread(p, 1, n, stdin) == n; }

static int rd_msg(unsigned char *buf, unsigned short *len)
{
    return rd(len, 2) && *len <= BUF && (*len == 0 || rd(buf, *len));
}

int main(void)
{
    static fmpc_state state;
    static unsigned char params[BUF], parent[BUF], kc[256], kp[256];
    unsigned char keyed;
    unsigned short ids[4], lc, lp, pl, sl;
    fmpc_keys keys;
    if (!rd(&keyed, 1) || !rd(ids, 8) || !rd_msg(kc, &lc) || !rd_msg(kp, &lp)) return 2;
    keys.n_identities = ids[0];
    keys.me = ids[1];
    keys.coordinator = ids[2];
    keys.parent = ids[3];
    keys.coordinator_key = lc ? kc : 0;
    keys.coordinator_key_len = lc;
    keys.parent_key = lp ? kp : 0;
    keys.parent_key_len = lp;
    fmpc_init(&state, keyed ? &keys : 0);
    for (;;) {
        fmpc_inputs in;
        double pose[3], wheels[2], out[5];
        int flags, i;
        if (!rd(&in.now, 8)) return 0; /* the bridge closed the pipe */
        unsigned char n;
        if (!rd(pose, 24) || !rd(&n, 1)) return 3;
        for (pl = 0; n > 0; --n) {
            fmpc_params m;
            fmpc_vstate v;
            if (pl > 0) { /* an earlier message of this tick: gate and filter now */
                if (fmpc_gate(&state, 0, params, pl, in.now, &m, &v) == 0) fmpc_offer(&state, &m, in.now);
                else state.bad_messages += 1;
            }
            if (!rd_msg(params, &pl)) return 3;
        }
        if (!rd(&n, 1)) return 3;
        for (sl = 0; n > 0; --n) {
            fmpc_params m;
            fmpc_vstate v;
            if (sl > 0) {
                if (fmpc_gate(&state, 1, parent, sl, in.now, &m, &v) != 0) state.bad_messages += 1;
                else if (!state.has_parent || v.time > state.parent.time) {
                    state.parent = v;
                    state.has_parent = 1;
                }
            }
            if (!rd_msg(parent, &sl)) return 3;
        }
        for (i = 0; i < 3; ++i) in.pose[i] = (fmpc_real)pose[i];
        in.params = pl ? params : 0;
        in.params_len = pl;
        in.parent = sl ? parent : 0;
        in.parent_len = sl;
        flags = fmpc_step(&state, &in, wheels);
        out[0] = (double)state.traj[0];
        out[1] = (double)state.traj[1];
        out[2] = (double)state.form[0];
        out[3] = (double)state.form[1];
        out[4] = state.traj_stop_at;
        fwrite(&flags, 4, 1, stdout);
        fwrite(wheels, 8, 2, stdout);
        fwrite(out, 8, 5, stdout);
        fflush(stdout);
    }
}
