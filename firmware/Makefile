# Native build of the firmware core, its tests, the pty harness and the benchmark.
#   make test            C unit tests under AddressSanitizer and UBSan (runs them)
#   make tests           builds them only: $(BUILD)/cip_tests [--vectors PATH]
#   make harness         the firmware on a pseudo-terminal: $(BUILD)/cip_harness
#   make codec-tool      $(BUILD)/cip_codec_tool (decodes frames for the Python cross-check)
#   make bench           per-tick work, median and p99 ns (runs it)
#   make callgrind       instructions per tick under valgrind (runs it)
#   make arm-size        the core for a Cortex-M4 (arm-none-eabi-gcc): flash and stack
#   make thumb-count     Thumb-2 instructions per tick under qemu-arm (user mode)
#   make board           the NUCLEO-F446RE image: $(BUILD)/board/cip_board.elf, .bin, .map
#   make qemu            the QEMU netduinoplus2 image: $(BUILD)/qemu/cip_qemu.elf (run it with
#                        qemu/run-qemu-rig)
#   BOARD_DEFS=-D... and QEMU_DEFS=-D... add defines to an image (into a fresh BUILD)
#   make clean
# BUILD=<dir> builds out of tree (the tests of the Python suite use a temporary one).

BUILD ?= build
CC ?= cc
VECTORS ?= $(CURDIR)/../test/data/device_protocol_vectors.txt

WARN := -std=c11 -Wall -Wextra -Werror -pedantic -Wshadow -Wstrict-prototypes \
        -Wmissing-prototypes -Wconversion -Wsign-conversion -Wcast-qual -Wundef
SAN := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer

CORE_SRC := core/cip_codec.c core/cip_framer.c core/cip_encoder.c core/cip_stepgen.c \
            core/cip_txbuf.c core/cip_device.c
FW_SRC := $(CORE_SRC) core/cip_firmware.c
CORE_HDR := $(wildcard core/*.h) hal.h
TEST_SRC := tests/test_main.c tests/test_codec.c tests/test_fuzz.c tests/test_device.c \
            tests/test_stepgen.c tests/test_firmware.c tests/fake_hal.c tests/msgfields.c tests/rig.c
TEST_HDR := $(wildcard tests/*.h)

.PHONY: all tests test harness codec-tool bench callgrind arm-size thumb-count board qemu clean

all: $(BUILD)/cip_tests $(BUILD)/cip_harness $(BUILD)/cip_codec_tool $(BUILD)/cip_bench

$(BUILD):
	mkdir -p $(BUILD)

# The sanitized objects compile one per file, so that make -j spreads them.
SAN_OBJ := $(patsubst %.c,$(BUILD)/san/%.o,$(FW_SRC) $(TEST_SRC))

$(BUILD)/san/%.o: %.c $(CORE_HDR) $(TEST_HDR)
	@mkdir -p $(dir $@)
	$(CC) $(WARN) -O1 -g $(SAN) -c -o $@ $<

$(BUILD)/cip_tests: $(SAN_OBJ) | $(BUILD)
	$(CC) $(SAN) -o $@ $(SAN_OBJ)

tests: $(BUILD)/cip_tests

test: $(BUILD)/cip_tests
	ASAN_OPTIONS=detect_leaks=1:abort_on_error=0 UBSAN_OPTIONS=print_stacktrace=1 \
	    $(BUILD)/cip_tests --vectors $(VECTORS)

$(BUILD)/cip_harness: $(FW_SRC) harness/harness.c harness/pendulum.c harness/pendulum.h \
                      $(CORE_HDR) | $(BUILD)
	$(CC) $(WARN) -O2 -g -D_XOPEN_SOURCE=700 -o $@ $(FW_SRC) harness/harness.c \
	    harness/pendulum.c -lm

harness: $(BUILD)/cip_harness

TOOL_OBJ := $(patsubst %.c,$(BUILD)/san/%.o,core/cip_codec.c tests/codec_tool.c \
                                             tests/msgfields.c)
$(BUILD)/cip_codec_tool: $(TOOL_OBJ) | $(BUILD)
	$(CC) $(SAN) -o $@ $(TOOL_OBJ)

codec-tool: $(BUILD)/cip_codec_tool

$(BUILD)/cip_bench: $(CORE_SRC) bench/bench.c $(CORE_HDR) | $(BUILD)
	$(CC) $(WARN) -O2 -g -D_POSIX_C_SOURCE=200809L -o $@ $(CORE_SRC) bench/bench.c

bench: $(BUILD)/cip_bench
	$(BUILD)/cip_bench

CALLGRIND_TICKS := 20000
callgrind: $(BUILD)/cip_bench
	@for mode in typical worst; do \
	    flag=; [ $$mode = worst ] && flag=--worst; \
	    valgrind -q --tool=callgrind --callgrind-out-file=$(BUILD)/callgrind.$$mode \
	        --toggle-collect=bench_tick $(BUILD)/cip_bench --quiet $$flag \
	        --ticks $(CALLGRIND_TICKS) >/dev/null || exit 1; \
	    ir=$$(callgrind_annotate $(BUILD)/callgrind.$$mode | \
	          awk '/PROGRAM TOTALS/ {gsub(",", "", $$1); print $$1}'); \
	    echo "$$mode: $$ir instructions in bench_tick over $(CALLGRIND_TICKS) ticks:" \
	         "$$((ir / $(CALLGRIND_TICKS))) per tick"; \
	    callgrind_annotate $(BUILD)/callgrind.$$mode | grep -E '^ *[0-9,]+ \(' | head -9; \
	done

# Cross-checks for a Cortex-M4 (optional: apt-get install gcc-arm-none-eabi
# libnewlib-arm-none-eabi qemu-user). Not part of the tests.
ARM_CC ?= arm-none-eabi-gcc
ARM_FLAGS := $(WARN) -mcpu=cortex-m4 -mthumb -mfloat-abi=soft -O2
ARM_LINK := -ffreestanding -nostdlib -static -Wl,-Ttext=0x10000 -Wl,--entry=_start

arm-size: $(FW_SRC) $(CORE_HDR) | $(BUILD)
	mkdir -p $(BUILD)/arm
	for f in $(FW_SRC); do \
	    $(ARM_CC) $(ARM_FLAGS) -ffunction-sections -fstack-usage -c $$f \
	        -o $(BUILD)/arm/$$(basename $$f .c).o || exit 1; done
	arm-none-eabi-size -t $(BUILD)/arm/*.o
	cat $(BUILD)/arm/*.su | sort -t'	' -k2 -n | tail -8

thumb-count: $(CORE_SRC) bench/bench_arm.c $(CORE_HDR) | $(BUILD)
	mkdir -p $(BUILD)/arm
	@for worst in 0 1; do \
	    for ticks in 200 400; do \
	        $(ARM_CC) $(ARM_FLAGS) $(ARM_LINK) -DWORST=$$worst -DTICKS=$$ticks \
	            -o $(BUILD)/arm/bench_$${worst}_$${ticks} $(CORE_SRC) bench/bench_arm.c -lc -lgcc \
	            || exit 1; \
	        qemu-arm -singlestep -d nochain,exec -D $(BUILD)/arm/trace \
	            $(BUILD)/arm/bench_$${worst}_$${ticks} || exit 1; \
	        eval n$$ticks=$$(grep -c '^Trace' $(BUILD)/arm/trace); \
	    done; \
	    echo "worst=$$worst: $$n200 instructions for 200 ticks, $$n400 for 400:" \
	         "$$(( (n400 - n200) / 200 )) per tick"; \
	done; rm -f $(BUILD)/arm/trace

# ---- images for an STM32F4 (apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi) ----
# Hard-float ABI on the Cortex-M4F. The core has no floating point; the QEMU image's
# simulated pendulum computes in double, which the single-precision FPU leaves to
# libgcc's soft-float routines. -ffp-contract=off keeps its operations as written.
# -fcallgraph-info=su writes the call graph with each function's stack frame (.ci), from
# which boards/image_report.py takes the deepest chain.
ARM_CPU := -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard
IMG_CFLAGS := $(WARN) $(ARM_CPU) -O2 -g -ffunction-sections -fdata-sections -ffp-contract=off \
              -fstack-usage -fcallgraph-info=su
IMG_LDFLAGS := $(ARM_CPU) -nostartfiles --specs=nano.specs -Tboards/stm32f4.ld -Wl,--gc-sections
IMG_LIBS := -Wl,--start-group -lc -lm -lgcc -Wl,--end-group
IMG_HDR := $(CORE_HDR) $(wildcard boards/*.h) harness/pendulum.h
STM32_SRC := boards/stm32f4_startup.c boards/stm32f4_usart.c
BOARD_SRC := $(STM32_SRC) boards/nucleo_f446re/board.c $(FW_SRC)
QEMU_SRC := $(STM32_SRC) qemu/qemu_main.c harness/pendulum.c $(FW_SRC)
BOARD_OBJ := $(patsubst %.c,$(BUILD)/board/obj/%.o,$(BOARD_SRC))
QEMU_OBJ := $(patsubst %.c,$(BUILD)/qemu/obj/%.o,$(QEMU_SRC))
QEMU_DEFS ?=
BOARD_DEFS ?=

$(BUILD)/board/obj/%.o: %.c $(IMG_HDR)
	@mkdir -p $(dir $@)
	$(ARM_CC) $(IMG_CFLAGS) $(BOARD_DEFS) -c -o $@ $<

# USART_TX_SYNC: QEMU's USART sends synchronously (boards/stm32f4_usart.c).
$(BUILD)/qemu/obj/%.o: %.c $(IMG_HDR)
	@mkdir -p $(dir $@)
	$(ARM_CC) $(IMG_CFLAGS) -DUSART_TX_SYNC $(QEMU_DEFS) -c -o $@ $<

$(BUILD)/board/cip_board.elf: $(BOARD_OBJ) boards/stm32f4.ld boards/nucleo_f446re/memory.ld
	$(ARM_CC) $(IMG_LDFLAGS) -Lboards/nucleo_f446re -Wl,-Map=$(BUILD)/board/cip_board.map \
	    -o $@ $(BOARD_OBJ) $(IMG_LIBS)

$(BUILD)/board/cip_board.bin: $(BUILD)/board/cip_board.elf
	arm-none-eabi-objcopy -O binary $< $@

board: $(BUILD)/board/cip_board.bin
	arm-none-eabi-size $(BUILD)/board/cip_board.elf
	python3 boards/image_report.py --flash 524288 --ram 131072 $(BUILD)/board/cip_board.elf \
	    $(BUILD)/board/obj

$(BUILD)/qemu/cip_qemu.elf: $(QEMU_OBJ) boards/stm32f4.ld qemu/memory.ld
	$(ARM_CC) $(IMG_LDFLAGS) -Lqemu -Wl,-Map=$(BUILD)/qemu/cip_qemu.map -o $@ $(QEMU_OBJ) \
	    $(IMG_LIBS)

qemu: $(BUILD)/qemu/cip_qemu.elf
	arm-none-eabi-size $(BUILD)/qemu/cip_qemu.elf
	python3 boards/image_report.py --flash 1048576 --ram 131072 $(BUILD)/qemu/cip_qemu.elf \
	    $(BUILD)/qemu/obj

clean:
	rm -rf $(BUILD)
