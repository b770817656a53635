/*
 * The firmware on an emulated STM32F405 (QEMU's netduinoplus2, Cortex-M4F): the core of
 * firmware/core/ cross-compiled, with hal.h implemented on the chip's own peripherals as
 * QEMU 7.2 models them and on a simulated rig compiled into the image.
 *
 * - Link: USART1, the one QEMU connects to the first -serial (stm32f405_soc maps its
 *   USARTs in the order USART1, USART2, ... onto serial_hd(0), serial_hd(1), ...),
 *   driven through its registers by the board's interrupt-driven driver, built with
 *   USART_TX_SYNC (boards/stm32f4_usart.c). run-qemu-rig puts a mux chardev under it,
 *   which hands over the next received byte as DR is read: the receive interrupt takes
 *   a whole frame at once.
 * - Monitor: USART2 (the second -serial): a line of rig figures every 10 ticks, and the
 *   debug command "stall" (see below). It is not part of the protocol.
 * - Time: TIM5 as a free-running 1 MHz counter. QEMU's STM32F2XX timer model counts at
 *   1 GHz of the virtual clock whatever RCC says (its RCC is not modelled), so PSC = 999;
 *   the virtual clock follows the host's monotonic clock unless -icount is given.
 *   TIM2 at PSC 0 counts nanoseconds of the virtual clock: the work of each tick (under
 *   -icount shift=0 one instruction is one nanosecond, so this counts instructions).
 * - Idle: SysTick (ARMv7-M B3.3, on the 168 MHz core clock of the machine) is loaded
 *   with the time to the next tick and the core waits in WFI; the USART interrupts wake
 *   it when bytes arrive. The timer interrupts of QEMU 7.2's STM32 timer model are not
 *   usable (the alarm is set relative to the wrong origin), SysTick's are.
 * - Watchdog: QEMU 7.2 maps the IWDG as an unimplemented device (writes ignored, reads
 *   0), so the SysTick interrupt plays it: when the main loop has not called
 *   hal_watchdog_kick() for WATCHDOG_US it requests a system reset through SCB AIRCR
 *   SYSRESETREQ (ARMv7-M B3.2.6), which QEMU emulates as a reset of the whole machine.
 *   Unlike the IWDG it does not catch a loop that hangs with interrupts masked.
 * - The rig: the cart follows the step pulses exactly (steps_per_m); its encoder is a
 *   32-bit counter, the pendulum's a 16-bit one (extended by the core); end stops at
 *   |x| >= 0.5 m; the pendulum is harness/pendulum.c, the paper's model, in double
 *   precision (the Cortex-M4F's FPU is single precision, so doubles are computed by
 *   libgcc's IEEE soft-float routines and newlib's libm: the same operations as the
 *   host harness). It is held at its initial state until the outputs are first enabled
 *   (the harness's --clamp). The rig lives in the chip's RAM: a reset restarts it.
 *
 * Debug command (this image only): the line "stall" on the monitor USART makes the main
 * loop hang in a WFI loop with interrupts enabled; the watchdog resets the chip and the
 * host sees STATE frames with POWER_ON again.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "../boards/stm32f4_regs.h"
#include "../boards/stm32f4_startup.h"
#include "../boards/stm32f4_usart.h"
#include "../core/cip_firmware.h"
#include "../hal.h"
#include "../harness/pendulum.h"

#define PI 3.14159265358979323846

/* The rig's initial state, in micrometres and microradians (the paper's start:
 * x = 0.036 m, theta = 0.124 rad, at rest). */
#ifndef QEMU_X0_UM
#define QEMU_X0_UM 36000
#endif
#ifndef QEMU_THETA0_URAD
#define QEMU_THETA0_URAD 124000
#endif

#define COUNTS_PER_M 80000u
#define COUNTS_PER_REV 1024u
#define STEPS_PER_M 80000u
#define END_STOP_M 0.5

#define CORE_HZ 168000000u   /* netduinoplus2's SYSCLK: SysTick's clock */
#define TIMER_HZ 1000000000u /* QEMU's STM32F2XX timer model */
#define LATE_AFTER_US 500u
#define WATCHDOG_US 100000u
#define WAKE_LEAD_US 30      /* wake this long before a tick is due, then spin to it */
#define MONITOR_EVERY 10u    /* ticks per monitor line */

static cip_fw_t fw;
static cip_board_t board;
static usart_port_t link;
static usart_port_t monitor;
static volatile uint32_t last_kick_us;

/* ---- the simulated rig -------------------------------------------------------------- */

typedef struct {
    pendulum_t pend;
    int64_t motor_steps;
    double velocity_m_s; /* over the current tick */
    int32_t steps;       /* the request of the tick */
    int32_t rate;
    int enabled;
    int released;
} rig_t;

static rig_t rig;

static double cart_x(void)
{
    return QEMU_X0_UM * 1e-6 + (double)rig.motor_steps / (double)STEPS_PER_M;
}

/* One tick of the rig with the outputs the firmware set (as the harness's hal_step_output:
 * a velocity change kicks the pendulum, then 1 ms at constant velocity). */
static void rig_advance(void)
{
    double v = (rig.rate / 1000.0) * (1.0 / STEPS_PER_M);
    rig.motor_steps += rig.steps;
    if (!rig.released) {
        if (!rig.enabled)
            return;
        rig.released = 1;
    }
    pendulum_kick(&rig.pend, v - rig.velocity_m_s);
    pendulum_rk4(&rig.pend, CIP_TICK_US * 1e-6);
    rig.velocity_m_s = v;
}

/* ---- hal.h -------------------------------------------------------------------------- */

uint32_t hal_time_us(void)
{
    return TIM5->CNT;
}

uint32_t hal_encoder_read(hal_encoder_t which)
{
    if (which == HAL_ENCODER_CART) {
        double counts = floor(cart_x() * COUNTS_PER_M + 0.5);
        return (uint32_t)(int64_t)counts;
    }
    double counts = floor(rig.pend.theta * (COUNTS_PER_REV / (2.0 * PI)) + 0.5);
    return (uint32_t)(int64_t)counts & 0xFFFFu;
}

unsigned hal_encoder_bits(hal_encoder_t which)
{
    return which == HAL_ENCODER_CART ? 32u : 16u;
}

void hal_step_output(int32_t steps, int32_t rate_millisteps_s)
{
    rig.steps = steps;
    rig.rate = rate_millisteps_s;
}

void hal_driver_enable(int on)
{
    rig.enabled = on;
}

int hal_end_stop_neg(void)
{
    return cart_x() <= -END_STOP_M;
}

int hal_end_stop_pos(void)
{
    return cart_x() >= END_STOP_M;
}

int hal_driver_fault(void)
{
    return 0;
}

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    return usart_read(&link, buf, cap);
}

size_t hal_uart_write(const uint8_t *buf, size_t n)
{
    return usart_write(&link, buf, n);
}

void hal_watchdog_kick(void)
{
    last_kick_us = TIM5->CNT;
}

/* ---- interrupts --------------------------------------------------------------------- */

void USART1_IRQHandler(void)
{
    usart_isr(&link);
}

void USART2_IRQHandler(void)
{
    usart_isr(&monitor);
}

void SysTick_Handler(void)
{
    if (TIM5->CNT - last_kick_us > WATCHDOG_US)
        SCB->AIRCR = SCB_AIRCR_SYSRESETREQ;
}

void hard_fault_handler(void)
{
    SCB->AIRCR = SCB_AIRCR_SYSRESETREQ; /* what the IWDG would do, at once */
    for (;;) {
    }
}

/* ---- the monitor -------------------------------------------------------------------- */

typedef struct {
    uint32_t ticks, armed, applied, late_before;
    uint32_t theta_max_urad, x_max_um;
    uint32_t work_max_ns, work_sum_ns;
    uint32_t gap_max, latency_max_us, latency_sum_us;
    uint32_t last_command_seq;
} window_t;

static window_t win;
static uint32_t since_command; /* ticks ARMED since the last applied COMMAND */

/* t_us of the last STATEs by their seq, to time a COMMAND from the STATE it answers
 * (its state_seq) to its arrival (spec 7.6); a COMMAND outlives its timeout long
 * before its STATE leaves the ring. */
#define STATE_RING 256u
static struct {
    uint32_t seq, t_us;
} states[STATE_RING];
static char line_in[16];
static size_t line_len;

/* " value" in decimal at p; returns the end. */
static char *put_number(char *p, uint32_t magnitude, int negative)
{
    char digits[10];
    int n = 0;
    do {
        digits[n++] = (char)('0' + magnitude % 10u);
        magnitude /= 10u;
    } while (magnitude != 0);
    *p++ = ' ';
    if (negative)
        *p++ = '-';
    while (n > 0)
        *p++ = digits[--n];
    return p;
}

static char *put_u32(char *p, uint32_t v)
{
    return put_number(p, v, 0);
}

static char *put_i32(char *p, int32_t v)
{
    return v < 0 ? put_number(p, (uint32_t)0 - (uint32_t)v, 1) : put_number(p, (uint32_t)v, 0);
}

static void monitor_write(const char *text, size_t n)
{
    while (n > 0) {
        size_t sent = usart_write(&monitor, (const uint8_t *)text, n);
        text += sent;
        n -= sent;
    }
}

static uint32_t abs_micro(double v)
{
    double a = fabs(v) * 1e6;
    return a >= 4294967295.0 ? 0xFFFFFFFFu : (uint32_t)a;
}

/* After each tick: the figures of the window, and its line every MONITOR_EVERY ticks:
 *   tick t_us mode faults ticks armed applied late theta_urad theta_max_urad x_um
 *   x_max_um work_max_ns work_sum_ns rx_lost gap_max latency_max_us latency_sum_us
 * (counts and maxima over the window's ticks; theta and x now; work in ns of the
 * virtual clock for cip_fw_poll runs that ran a tick; gap: ticks ARMED since the last
 * applied COMMAND, 0 at a tick that applied one; latency over the applied COMMANDs,
 * from the latch of the STATE each answers to its arrival, spec 7.6). */
static void monitor_tick(uint32_t work_ns)
{
    uint32_t theta = abs_micro(rig.pend.theta), x = abs_micro(cart_x());
    uint32_t state_seq = fw.dev.tx_seq - 1u; /* STATE is the tick's last frame */
    states[state_seq % STATE_RING].seq = state_seq;
    states[state_seq % STATE_RING].t_us = fw.next_tick_us - CIP_TICK_US;
    int applied = fw.dev.command_seq != win.last_command_seq;
    win.ticks++;
    win.armed += fw.dev.mode == CIP_MODE_ARMED;
    win.applied += (uint32_t)applied;
    win.last_command_seq = fw.dev.command_seq;
    since_command = fw.dev.mode != CIP_MODE_ARMED ? 0u : applied ? 0u : since_command + 1u;
    win.gap_max = since_command > win.gap_max ? since_command : win.gap_max;
    if (applied) {
        uint32_t k = fw.dev.command_state_seq % STATE_RING;
        uint32_t latency = 0xFFFFFFFFu; /* not a STATE of the last STATE_RING ticks */
        if (states[k].seq == fw.dev.command_state_seq) {
            latency = fw.dev.command_rx_us - states[k].t_us;
            win.latency_sum_us += latency;
        }
        win.latency_max_us = latency > win.latency_max_us ? latency : win.latency_max_us;
    }
    win.theta_max_urad = theta > win.theta_max_urad ? theta : win.theta_max_urad;
    win.x_max_um = x > win.x_max_um ? x : win.x_max_um;
    win.work_max_ns = work_ns > win.work_max_ns ? work_ns : win.work_max_ns;
    win.work_sum_ns += work_ns;
    if (win.ticks < MONITOR_EVERY)
        return;
    char text[256];
    char *p = text;
    p = put_u32(p, fw.ticks - 1u);
    p = put_u32(p, fw.next_tick_us - CIP_TICK_US);
    p = put_u32(p, fw.dev.mode);
    p = put_u32(p, fw.dev.faults);
    p = put_u32(p, win.ticks);
    p = put_u32(p, win.armed);
    p = put_u32(p, win.applied);
    p = put_u32(p, fw.late_ticks - win.late_before);
    p = put_i32(p, (int32_t)floor(rig.pend.theta * 1e6 + 0.5));
    p = put_u32(p, win.theta_max_urad);
    p = put_i32(p, (int32_t)floor(cart_x() * 1e6 + 0.5));
    p = put_u32(p, win.x_max_um);
    p = put_u32(p, win.work_max_ns);
    p = put_u32(p, win.work_sum_ns);
    p = put_u32(p, link.rx_lost);
    p = put_u32(p, win.gap_max);
    p = put_u32(p, win.latency_max_us);
    p = put_u32(p, win.latency_sum_us);
    *p++ = '\n';
    monitor_write(text + 1, (size_t)(p - text - 1));
    uint32_t seq = win.last_command_seq;
    memset(&win, 0, sizeof win);
    win.last_command_seq = seq;
    win.late_before = fw.late_ticks;
}

static void stall(void)
{
    for (;;)
        __asm__ volatile("wfi");
}

static void monitor_input(void)
{
    uint8_t c;
    while (usart_read(&monitor, &c, 1) == 1) {
        if (c != '\n' && c != '\r') {
            if (line_len < sizeof line_in)
                line_in[line_len++] = (char)c;
            continue;
        }
        if (line_len == 5 && memcmp(line_in, "stall", 5) == 0)
            stall();
        line_len = 0;
    }
}

/* ---- start-up and the loop ---------------------------------------------------------- */

static void timers_init(void)
{
    /* TIM5: us of device time; TIM2: ns for the work figures. PSC takes effect at the
     * update event that UG forces (RM0090 18.3.1). */
    TIM5->PSC = TIMER_HZ / 1000000u - 1u;
    TIM5->ARR = 0xFFFFFFFFu;
    TIM5->EGR = TIM_EGR_UG;
    TIM5->CR1 = TIM_CR1_CEN;
    TIM2->PSC = 0;
    TIM2->ARR = 0xFFFFFFFFu;
    TIM2->EGR = TIM_EGR_UG;
    TIM2->CR1 = TIM_CR1_CEN;
    last_kick_us = TIM5->CNT;
    SYSTICK->LOAD = CORE_HZ / 1000u - 1u;
    SYSTICK->VAL = 0;
    SYSTICK->CTRL = SYSTICK_CTRL_ENABLE | SYSTICK_CTRL_TICKINT | SYSTICK_CTRL_CLKSOURCE;
}

/* Sleep until an interrupt when no byte waits and the next tick is further away than
 * WAKE_LEAD_US; SysTick is loaded to fire that long before it. PRIMASK is set across the
 * check so that an interrupt between the check and WFI still wakes it (WFI wakes on a
 * pending interrupt whatever PRIMASK says, ARMv7-M B1.5.19). */
#ifndef QEMU_IDLE_WFI
#define QEMU_IDLE_WFI 1
#endif
static void idle(void)
{
    if (!QEMU_IDLE_WFI)
        return;
    uint32_t key = irq_save();
    int32_t until = cip_fw_until_tick(&fw);
    if (!usart_rx_pending(&link) && !usart_rx_pending(&monitor) && until > 2 * WAKE_LEAD_US) {
        SYSTICK->LOAD = (uint32_t)(until - WAKE_LEAD_US) * (CORE_HZ / 1000000u) - 1u;
        SYSTICK->VAL = 0;
        __asm__ volatile("wfi");
    }
    irq_restore(key);
}

int main(void)
{
    static const char id[] = "cip-fw-qemu-f405";
    timers_init();
    /* BRR as for 2 Mbaud at the F405's 84 MHz APB2; QEMU's model ignores the rate. */
    usart_init(&link, USART1, 84000000u / 2000000u);
    usart_init(&monitor, USART2, 42000000u / 115200u);
    nvic_enable(IRQ_USART1, 1);
    nvic_enable(IRQ_USART2, 2);

    memcpy(board.firmware_id, id, sizeof id - 1);
    board.firmware_version = (0u << 16) | (1u << 8) | 0u;
    board.cart_counts_per_m = COUNTS_PER_M;
    board.pendulum_counts_per_rev = COUNTS_PER_REV;
    board.steps_per_m = STEPS_PER_M;
    board.max_rate_millisteps_s = 400000000u; /* the simulated rig has no pulse timer limit */
    board.max_accel_steps_s2 = 16000000u;
    board.min_command_timeout_us = 2000;
    board.max_command_timeout_us = 1000000;
    board.end_stop_modes = 3;

    pendulum_init_paper(&rig.pend, QEMU_THETA0_URAD * 1e-6, 0.0);
    cip_fw_init(&fw, &board, LATE_AFTER_US);
    static const char boot[] = "# cip-fw-qemu-f405 boot\n";
    monitor_write(boot, sizeof boot - 1);
    for (;;) {
        uint32_t ticks = fw.ticks;
        uint32_t t0 = TIM2->CNT;
        cip_fw_poll(&fw);
        uint32_t work = TIM2->CNT - t0;
        if (fw.ticks != ticks) {
            rig_advance();
            monitor_tick(work);
        }
        monitor_input();
        idle();
    }
}
