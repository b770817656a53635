/* The board of the paper's rig as the tests, the harness-free benchmarks and their Cortex-M4
 * build describe it: 80000 counts/m on the cart, 1024 counts/rev on the pendulum, 80000
 * microsteps/m, and the step generator's limits. A port fills its own cip_board_t. */
#ifndef CIP_PAPER_BOARD_H
#define CIP_PAPER_BOARD_H

#include <string.h>

#include "core/cip_device.h"

/* Every field but firmware_version (0) from the paper's rig; id is at most 16 bytes. */
static inline void cip_paper_board(cip_board_t *board, const char *id)
{
    memset(board, 0, sizeof *board);
    memcpy(board->firmware_id, id, strlen(id));
    board->cart_counts_per_m = 80000;
    board->pendulum_counts_per_rev = 1024;
    board->steps_per_m = 80000;
    board->max_rate_millisteps_s = 400000000u;
    board->max_accel_steps_s2 = 16000000u;
    board->min_command_timeout_us = 2000;
    board->max_command_timeout_us = 1000000;
    board->end_stop_modes = 3;
}

#endif
