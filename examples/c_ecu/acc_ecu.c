/*
 * acc_ecu.c -- an ACC-only follower ECU for ecu-sim, in plain C (C99 + POSIX sockets).
 *
 * It includes nothing of the project: its only contract is dbc/platoon.dbc (IDs, bit positions,
 * scales, E2E attributes) and the documented socketcand rawmode protocol of the hub (README.md,
 * "The bus"; docs/architecture.md).  Build and run (see README.md beside this file):
 *
 *     cc -O2 -Wall -Wextra -o acc_ecu acc_ecu.c -lm
 *     ./acc_ecu --host 127.0.0.1 --port 29536 --channel vcan0 --vehicle 3
 *
 * One step (DESIGN section 3): the plant sends PLANT_Radar_i and PLANT_Ego_i of step k, then
 * SIM_Sync(k).  On SIM_Sync(k) this ECU computes the ACC command of Gong et al. (2019), eq. 16
 * with alpha = beta = 0 (no feedforward), and answers V2V_BSM_i, ECU_AccelCmd_i and ECU_Status_i,
 * in that order.  SIM_Sync with Step = 0xFFFFFFFF ends the run: exit 0.
 */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#ifndef MSG_NOSIGNAL
#define MSG_NOSIGNAL 0
#endif

/* ---- the DBC's ID plan and E2E data IDs (dbc/platoon.dbc, BO_ lines and BA_ "E2EDataID") ---- */
#define ID_SIM_SYNC 0x010u     /* BO_ 16 SIM_Sync: 4 bytes, Step : 0|32@1+ */
#define ID_ACCEL_CMD 0x100u    /* BO_ 256+i ECU_AccelCmd_i: 4 bytes, E2EDataID i */
#define ID_RADAR 0x200u        /* BO_ 512+i PLANT_Radar_i: 5 bytes */
#define ID_EGO 0x280u          /* BO_ 640+i PLANT_Ego_i: 8 bytes */
#define ID_BSM 0x400u          /* BO_ 1024+i V2V_BSM_i: 8 bytes, E2EDataID 0x80 + i */
#define ID_STATUS 0x600u       /* BO_ 1536+i ECU_Status_i: 8 bytes, alive counter, no CRC */
#define DATA_ID_BSM_BASE 0x80u
#define END_OF_RUN 0xFFFFFFFFu /* SIM_Sync Step that ends the run */
#define MAX_VEHICLE 32         /* the DBC has ECU_1 .. ECU_32 */
#define MODE_ACC 3             /* VAL_ ECU_Status Mode: 3 "ACC", 7 "FAULT" */
#define MODE_FAULT 7

/* ---- parameters: the paper's Table 1 (ACC), the scenario's h_d, L, vehicle length, T ---- */
static double w_acc = 1.45, h_d = 1.0, L_stand = 5.0, veh_len = 5.0, T_step = 0.1;
/* fail-safe (README.md "What it does not do"): hold, then brake gently */
#define HOLD_STEPS 5   /* 0.5 s: hold the last command while blind */
#define FS_DECEL 2.0   /* m/s^2 */
#define FS_JERK 2.5    /* m/s^3 */

/* SIGUSR1 asks for the answer-time figures so far (printed from the main loop, not the handler).
 * The handler is installed without SA_RESTART, so poll/recv/send do see EINTR, and handle it. */
static volatile sig_atomic_t report_wanted;
static void on_usr1(int sig)
{
    (void)sig;
    report_wanted = 1;
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

/* ---- AUTOSAR E2E profile 2: CRC-8, polynomial 0x2F, init 0xFF, final XOR 0xFF (CRC-8/AUTOSAR),
 * over data bytes 1..n-1 followed by the message's E2EDataID; the CRC goes to byte 0 (signal CRC
 * 0|8), the alive counter k mod 16 to the low nibble of byte 1 (signal Counter 8|4). ---- */
static uint8_t crc8_byte(uint8_t byte)
{
    unsigned r = byte;
    for (int b = 0; b < 8; b++)
        r = (r & 0x80u) ? (r << 1) ^ 0x2Fu : r << 1;
    return (uint8_t)r;
}

static void e2e_protect(uint8_t *data, int len, uint8_t data_id, uint32_t k)
{
    data[1] = (uint8_t)((data[1] & 0xF0u) | (k & 0x0Fu));
    uint8_t r = 0xFF;
    for (int i = 1; i < len; i++)
        r = crc8_byte((uint8_t)(r ^ data[i]));
    r = crc8_byte((uint8_t)(r ^ data_id));
    data[0] = (uint8_t)(r ^ 0xFFu);
}

/* ---- signals: every one in the DBC is Intel (@1, little-endian); the ones used here are byte
 * aligned or single bits.  Encoding follows cantools: raw = round(phys / scale), ties to even
 * (Python's round(); rint() in the default rounding mode), saturated to the signal's range. ---- */
static uint32_t get_le(const uint8_t *d, int byte, int n)
{
    uint32_t v = 0;
    for (int i = n - 1; i >= 0; i--)
        v = (v << 8) | d[byte + i];
    return v;
}

static void put_le(uint8_t *d, int byte, int n, uint32_t v)
{
    for (int i = 0; i < n; i++)
        d[byte + i] = (uint8_t)(v >> (8 * i));
}

static int32_t quantise(double phys, double scale, int32_t lo, int32_t hi)
{
    if (phys != phys)
        return 0; /* NaN never reaches here (inputs are decoded integers); be safe anyway */
    double raw = rint(phys / scale);
    return raw < lo ? lo : raw > hi ? hi : (int32_t)raw;
}

/* ---- the socket: whole writes, and '<' ... '>' tokens out of a byte stream ---- */
static int sock = -1;

static int write_all(const char *buf, size_t n)
{
    while (n > 0) {
        ssize_t w = send(sock, buf, n, MSG_NOSIGNAL);
        if (w < 0 && errno == EINTR)
            continue;
        if (w <= 0)
            return -1;
        buf += w;
        n -= (size_t)w;
    }
    return 0;
}

#define RXBUF 8192
static char rx[RXBUF];
static size_t rx_len;
static int timeout_ms = 30000;

/* Next token "< ... >" into tok (without the brackets).  A read may hold part of a token or
 * several; the tail stays in rx for the next call.  Returns 1, 0 on end of stream, -1 on error. */
static int next_token(char *tok, size_t cap)
{
    for (;;) {
        char *lt = memchr(rx, '<', rx_len);
        if (lt == NULL) {
            rx_len = 0; /* nothing but garbage between tokens */
        } else {
            size_t off = (size_t)(lt - rx);
            char *gt = memchr(lt, '>', rx_len - off);
            if (gt != NULL) {
                size_t n = (size_t)(gt - lt - 1);
                if (n >= cap)
                    n = cap - 1; /* longer than any hub line: cut (it will not parse) */
                memcpy(tok, lt + 1, n);
                tok[n] = '\0';
                size_t used = (size_t)(gt - rx) + 1;
                memmove(rx, rx + used, rx_len - used);
                rx_len -= used;
                return 1;
            }
            if (off > 0) { /* keep the unterminated token at the front */
                memmove(rx, lt, rx_len - off);
                rx_len -= off;
            }
            if (rx_len == RXBUF)
                rx_len = 0; /* a token longer than the buffer: drop it */
        }
        struct pollfd p = {sock, POLLIN, 0};
        int pr = poll(&p, 1, timeout_ms);
        if (pr < 0 && errno == EINTR)
            continue;
        if (pr == 0) {
            fprintf(stderr, "acc_ecu: no data from the hub for %d ms\n", timeout_ms);
            return -1;
        }
        if (pr < 0)
            return -1;
        ssize_t r = recv(sock, rx + rx_len, RXBUF - rx_len, 0);
        if (r < 0 && errno == EINTR)
            continue;
        if (r <= 0)
            return r == 0 ? 0 : -1;
        rx_len += (size_t)r;
    }
}

/* The handshake: read "< hi >", "< ok >": the token must be exactly that word. */
static int expect(const char *word)
{
    char tok[256], w[64];
    if (next_token(tok, sizeof tok) != 1 || sscanf(tok, " %63s", w) != 1 || strcmp(w, word) != 0) {
        fprintf(stderr, "acc_ecu: handshake: expected < %s >\n", word);
        return -1;
    }
    return 0;
}

/* "< frame ID SEC.USEC HEXDATA >" (bus/hub_protocol.py FRAME_LINE) -> id, data, len; else -1. */
static int parse_frame(char *tok, uint32_t *id, uint8_t *data, int *len)
{
    char *save = NULL, *word = strtok_r(tok, " \t\r\n", &save);
    if (word == NULL || strcmp(word, "frame") != 0)
        return -1; /* < ok >, < echo >, < error CLASS SEC.USEC >: not frames */
    char *sid = strtok_r(NULL, " \t\r\n", &save);
    char *stamp = strtok_r(NULL, " \t\r\n", &save);
    char *hex = strtok_r(NULL, " \t\r\n", &save);
    if (sid == NULL || stamp == NULL || strlen(sid) > 8)
        return -1;
    char *end;
    *id = (uint32_t)strtoul(sid, &end, 16);
    if (*end != '\0')
        return -1;
    if (strlen(sid) == 8)
        *id |= 0x80000000u; /* an extended ID: never one of ours */
    size_t n = hex == NULL ? 0 : strlen(hex);
    if (n % 2 || n > 16)
        return -1;
    for (size_t i = 0; i < n / 2; i++) {
        unsigned b;
        if (sscanf(hex + 2 * i, "%2x", &b) != 1)
            return -1;
        data[i] = (uint8_t)b;
    }
    *len = (int)(n / 2);
    return 0;
}

/* "< send ID LEN B0 B1 ... >" appended to out. */
static size_t fmt_send(char *out, uint32_t id, const uint8_t *d, int len)
{
    size_t n = (size_t)sprintf(out, "< send %03X %d", (unsigned)id, len);
    for (int i = 0; i < len; i++)
        n += (size_t)sprintf(out + n, " %02X", d[i]);
    n += (size_t)sprintf(out + n, " >");
    return n;
}

static void usage(void)
{
    fprintf(stderr, "usage: acc_ecu --vehicle N [--host H] [--port P] [--channel C] [--w W] [--hd S]\n"
                    "               [--L M] [--length M] [--dt S] [--timeout S] [-q]\n");
    exit(2);
}

int main(int argc, char **argv)
{
    const char *host = "127.0.0.1", *port = "29536", *channel = "vcan0";
    int veh = 0, quiet = 0;
    for (int a = 1; a < argc; a++) {
        const char *o = argv[a], *v = a + 1 < argc ? argv[a + 1] : NULL;
        if (strcmp(o, "-q") == 0) { quiet = 1; continue; }
        if (v == NULL) usage();
        a++;
        if (strcmp(o, "--host") == 0) host = v;
        else if (strcmp(o, "--port") == 0) port = v;
        else if (strcmp(o, "--channel") == 0) channel = v;
        else if (strcmp(o, "--vehicle") == 0) veh = atoi(v);
        else if (strcmp(o, "--w") == 0) w_acc = atof(v);
        else if (strcmp(o, "--hd") == 0) h_d = atof(v);
        else if (strcmp(o, "--L") == 0) L_stand = atof(v);
        else if (strcmp(o, "--length") == 0) veh_len = atof(v);
        else if (strcmp(o, "--dt") == 0) T_step = atof(v);
        else if (strcmp(o, "--timeout") == 0) timeout_ms = (int)(atof(v) * 1000);
        else usage();
    }
    if (veh < 1 || veh > MAX_VEHICLE || !(w_acc > 0) || !(h_d > 0) || !(T_step > 0) || timeout_ms <= 0
        || strlen(channel) > 64)
        usage();

    /* ---- connect and the socketcand handshake: < hi >, < open CH >, < ok >, < rawmode >, < ok > */
    struct addrinfo hints = {0}, *res, *ai;
    hints.ai_socktype = SOCK_STREAM;
    int gai = getaddrinfo(host, port, &hints, &res);
    if (gai != 0) {
        fprintf(stderr, "acc_ecu: %s:%s: %s\n", host, port, gai_strerror(gai));
        return 1;
    }
    for (ai = res; ai != NULL; ai = ai->ai_next) {
        sock = socket(ai->ai_family, ai->ai_socktype, ai->ai_protocol);
        if (sock < 0)
            continue;
        int rc;
        do rc = connect(sock, ai->ai_addr, ai->ai_addrlen); while (rc < 0 && errno == EINTR);
        if (rc == 0)
            break;
        close(sock);
        sock = -1;
    }
    freeaddrinfo(res);
    if (sock < 0) {
        fprintf(stderr, "acc_ecu: cannot connect to %s:%s: %s\n", host, port, strerror(errno));
        return 1;
    }
    int one = 1; /* no Nagle: a step's three frames must not wait for an ACK */
    setsockopt(sock, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    char line[512];
    if (expect("hi") < 0) return 1;
    snprintf(line, sizeof line, "< open %s >", channel);
    if (write_all(line, strlen(line)) < 0 || expect("ok") < 0) return 1;
    if (write_all("< rawmode >", 11) < 0 || expect("ok") < 0) return 1;
    if (!quiet)
        fprintf(stderr, "acc_ecu: vehicle %d on %s:%s channel %s\n", veh, host, port, channel);

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_usr1; /* sa_flags 0: no SA_RESTART */
    sigemptyset(&sa.sa_mask);
    sigaction(SIGUSR1, &sa, NULL);

    const unsigned vid = (unsigned)veh;
    const uint32_t id_radar = ID_RADAR + vid, id_ego = ID_EGO + vid;
    /* this step's sensor frames (the last of each before SIM_Sync counts) */
    int have_radar = 0, have_ego = 0, radar_valid = 0;
    double range = 0, rate = 0, speed = 0, position = 0;
    /* state across steps: the command sent last, steps since the sensors were last usable */
    double u_last = 0.0;
    int blind = 0, steps = 0;
    double t_sum = 0, t_max = 0;

    char tok[512];
    for (;;) {
        int r = next_token(tok, sizeof tok);
        if (report_wanted) {
            report_wanted = 0;
            fprintf(stderr, "acc_ecu: %d steps; answer time mean %.1f us, max %.1f us\n", steps,
                    steps ? 1e6 * t_sum / steps : 0.0, 1e6 * t_max);
        }
        if (r <= 0) {
            fprintf(stderr, "acc_ecu: %s before the end of the run\n", r == 0 ? "the hub closed" : "read error");
            return 1;
        }
        uint32_t id;
        uint8_t d[8];
        int len;
        if (parse_frame(tok, &id, d, &len) < 0)
            continue;
        if (id == id_radar && len == 5) {
            /* PLANT_Radar_i: Range 0|16@1+ (0.01,0), RangeRate 16|16@1- (0.01,0), Valid 32|1@1+ */
            range = get_le(d, 0, 2) * 0.01;
            rate = (int16_t)get_le(d, 2, 2) * 0.01;
            radar_valid = d[4] & 1;
            have_radar = 1;
        } else if (id == id_ego && len == 8) {
            /* PLANT_Ego_i: Position 0|32@1- (0.01,0), Speed 32|16@1+ (0.01,0), Accel 48|16@1- */
            position = (int32_t)get_le(d, 0, 4) * 0.01;
            speed = get_le(d, 4, 2) * 0.01;
            have_ego = 1;
        } else if (id == ID_SIM_SYNC && len == 4) {
            uint32_t k = get_le(d, 0, 4); /* SIM_Sync: Step 0|32@1+ */
            if (k == END_OF_RUN)
                break;
            double t0 = now_s();
            int mode = MODE_ACC, radar_hold = 0, ego_hold = 0;
            double u, e = 0.0;
            if (have_radar && radar_valid && have_ego) {
                /* eq. 5: e = x_{i-1} - x_i - L - h_d v_i; the radar measures the bumper gap
                 * x_{i-1} - x_i - length.  eq. 16, ACC (alpha = beta = 0), with de/dt = dv - h_d u
                 * solved for u: u = (w^2 e + w dv) / (1 + w h_d)  (README.md "Discretisation", the
                 * default "exact" form; the literal eq. 19 is unstable for ACC) */
                e = range + (veh_len - L_stand) - h_d * speed;
                u = (w_acc * w_acc * e + w_acc * rate) / (1.0 + w_acc * h_d);
                blind = 0;
            } else if (++blind <= HOLD_STEPS) {
                u = u_last; /* blind for a moment: hold the last command */
                radar_hold = !(have_radar && radar_valid);
                ego_hold = !have_ego;
            } else {
                /* blind for longer: FAULT, ramp down to -FS_DECEL, never below standstill */
                mode = MODE_FAULT;
                double du = FS_JERK * T_step;
                u = fabs(-FS_DECEL - u_last) <= du ? -FS_DECEL : u_last + (u_last > -FS_DECEL ? -du : du);
                if (have_ego && speed + T_step * u < 0)
                    u = -speed / T_step;
            }
            int32_t u_raw = quantise(u, 0.001, -32768, 32767);
            u_last = u_raw * 0.001;

            char out[256];
            size_t n = 0;
            uint8_t f[8];
            /* V2V_BSM_i (8 bytes): CRC 0|8, Counter 8|4, Position 16|32@1- (0.01), Accel 48|16@1- (0.001) */
            memset(f, 0, sizeof f);
            put_le(f, 2, 4, (uint32_t)quantise(position, 0.01, INT32_MIN, INT32_MAX));
            put_le(f, 6, 2, (uint32_t)u_raw);
            e2e_protect(f, 8, (uint8_t)(DATA_ID_BSM_BASE + vid), k);
            n += fmt_send(out + n, ID_BSM + vid, f, 8);
            /* ECU_AccelCmd_i (4 bytes): CRC 0|8, Counter 8|4, AccelCmd 16|16@1- (0.001, m/s^2) */
            memset(f, 0, sizeof f);
            put_le(f, 2, 2, (uint32_t)u_raw);
            e2e_protect(f, 4, (uint8_t)vid, k);
            n += fmt_send(out + n, ID_ACCEL_CMD + vid, f, 4);
            /* ECU_Status_i (8 bytes): Mode 0|3, Alpha 3|1, Beta 4|1 (0: no V2V), Counter 8|4,
             * SpacingError 16|16@1- (0.01 m), RejectedFrames 32|8 (0: it checks no V2V),
             * Step 40|16 (k & 0xFFFF), RadarHold 56|1, EgoHold 57|1, Transfer 58|1 (0) */
            memset(f, 0, sizeof f);
            f[0] = (uint8_t)mode;
            f[1] = (uint8_t)(k & 0x0Fu);
            put_le(f, 2, 2, (uint32_t)quantise(e, 0.01, -32768, 32767));
            put_le(f, 5, 2, k & 0xFFFFu);
            f[7] = (uint8_t)(radar_hold | ego_hold << 1);
            n += fmt_send(out + n, ID_STATUS + vid, f, 8);
            if (write_all(out, n) < 0) {
                fprintf(stderr, "acc_ecu: send failed: %s\n", strerror(errno));
                return 1;
            }
            double dt = now_s() - t0;
            t_sum += dt;
            t_max = dt > t_max ? dt : t_max;
            steps++;
            have_radar = have_ego = 0; /* every step needs its own sensor frames */
        }
    }
    if (!quiet)
        fprintf(stderr, "acc_ecu: end of run after %d steps; answer time mean %.1f us, max %.1f us\n",
                steps, steps ? 1e6 * t_sum / steps : 0.0, 1e6 * t_max);
    close(sock);
    return 0;
}
