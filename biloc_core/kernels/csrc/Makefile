# C tests of the packed 1-bit kernel core, independent of Python:
#   make -C biloc_core/kernels/csrc test           native build, every dispatch path this CPU supports
#   make -C biloc_core/kernels/csrc test-aarch64   cross-compiled for aarch64 (scalar + NEON), run under qemu-user
# (the top-level `make ctest` / `make ctest-aarch64` call these). Needs: a C99 compiler; for aarch64 Debian's
# gcc-aarch64-linux-gnu and qemu-user (apt-get install gcc-aarch64-linux-gnu qemu-user).
CC ?= cc
CFLAGS ?= -O2
CROSS_CC ?= aarch64-linux-gnu-gcc
QEMU ?= qemu-aarch64
QEMU_LD_PREFIX ?= /usr/aarch64-linux-gnu
OUT ?= $(CURDIR)/../../../build/kernels
BK_FLAGS := -std=c99 -ffp-contract=off -Wall -Wextra -pedantic
SRC := bk_core.c bk_scalar.c bk_x86.c bk_neon.c bk_trunk.c bk_trunk_avx2.c bk_trunk_avx512.c bk_decode.c
HDR := bitkernels.h bk_internal.h

.PHONY: test test-aarch64 clean

$(OUT)/test_kernels: $(SRC) $(HDR) test_kernels.c
	mkdir -p $(OUT)
	$(CC) $(CFLAGS) $(BK_FLAGS) -o $@ $(SRC) test_kernels.c -lpthread -lm

$(OUT)/test_kernels_aarch64: $(SRC) $(HDR) test_kernels.c
	mkdir -p $(OUT)
	$(CROSS_CC) $(CFLAGS) $(BK_FLAGS) -o $@ $(SRC) test_kernels.c -lpthread -lm

test: $(OUT)/test_kernels
	$(OUT)/test_kernels

test-aarch64: $(OUT)/test_kernels_aarch64
	$(QEMU) -L $(QEMU_LD_PREFIX) $(OUT)/test_kernels_aarch64

clean:
	rm -f $(OUT)/test_kernels $(OUT)/test_kernels_aarch64
