# beamcal: the two commands are `make demo` and `make test`. See README.md.
SHELL := /bin/bash
PY := .venv/bin/python
JOBS ?= 2
CMAKE_COMMON := -G Ninja -Wno-dev
DEMO_OUT ?= out/demo

.PHONY: all setup build build-release build-python-ext build-sanitize build-gcc build-gcc-native test test-c test-cross test-python test-package package demo fuzz test-fuzz bench clean protocol

all: build

setup:
	@tools/setup.sh

# Release build (clang): binaries in build/bin/. Portable: the kernel's paths (generic, AVX2,
# AVX-512, NEON) are all built in and chosen at run time (-DBEAMCAL_NATIVE=ON adds -march=native
# to the rest).
build-release: setup
	@cmake -S . -B build $(CMAKE_COMMON) -DCMAKE_C_COMPILER=clang -DCMAKE_BUILD_TYPE=Release >/dev/null
	@cmake --build build -j $(JOBS)

# The cffi binding of the kernel (beamcal.fast): build/python/_beamcal_fast*.so, linking
# build/firmware/libbeamcal.a (tools/build_fast.py; skipped when up to date).
build-python-ext: build-release
	@$(PY) tools/build_fast.py --build build

# ASan + UBSan, with the same tests.
build-sanitize: setup
	@cmake -S . -B build-sanitize $(CMAKE_COMMON) -DCMAKE_C_COMPILER=clang -DCMAKE_BUILD_TYPE=Debug -DBEAMCAL_SANITIZE=address,undefined >/dev/null
	@cmake --build build-sanitize -j $(JOBS)

# gcc with -Werror, so both compilers stay warning-free; its ctest runs every kernel path this CPU
# has (c.<path>.<test>) against the same golden vectors.
build-gcc: setup
	@cmake -S . -B build-gcc $(CMAKE_COMMON) -DCMAKE_C_COMPILER=gcc -DCMAKE_BUILD_TYPE=RelWithDebInfo -DBEAMCAL_NATIVE=OFF >/dev/null
	@cmake --build build-gcc -j $(JOBS)

# gcc -Werror with -march=native (BEAMCAL_NATIVE=ON): the library only, compile check
build-gcc-native: setup
	@cmake -S . -B build-gcc-native $(CMAKE_COMMON) -DCMAKE_C_COMPILER=gcc -DCMAKE_BUILD_TYPE=Release -DBEAMCAL_NATIVE=ON >/dev/null
	@cmake --build build-gcc-native -j $(JOBS) --target beamcal

build: build-release

protocol:
	@$(PY) tools/gen_protocol.py

test-c: build-release build-sanitize build-gcc build-gcc-native
	@$(PY) tools/gen_protocol.py --check
	@$(PY) tools/gen_can.py --check
	ctest --test-dir build --output-on-failure -j $(JOBS)
	ctest --test-dir build-sanitize --output-on-failure -j $(JOBS)
	ctest --test-dir build-gcc --output-on-failure -j $(JOBS)

# the core library and its cmocka tests cross-built for aarch64 (NEON path) and s390x (big-endian),
# run under qemu-user: one ctest summary line per target (firmware/cmake/test-cross.sh)
test-cross: setup
	@JOBS=$(JOBS) firmware/cmake/test-cross.sh

# one BLAS thread: the adjustment's dense algebra is small, and threads only fight on 2 cores
test-python: build-release build-python-ext build-sanitize build-gcc
	OPENBLAS_NUM_THREADS=1 BEAMCAL_BUILD=$(CURDIR)/build $(PY) -m pytest -q tests/python --ignore=tests/python/test_package.py
	@echo "firmware against the float64 reference again with the portable gcc build (generic kernel paths):"
	OPENBLAS_NUM_THREADS=1 BEAMCAL_BUILD=$(CURDIR)/build-gcc $(PY) -m pytest -q tests/python/test_firmware_vs_reference.py
	@echo "daemon, replay and CAN tests again against the ASan+UBSan binaries:"
	OPENBLAS_NUM_THREADS=1 BEAMCAL_BUILD=$(CURDIR)/build-sanitize $(PY) -m pytest -q \
		tests/python/test_daemon.py tests/python/test_daemon_can.py tests/python/test_replay.py \
		tests/python/test_config.py tests/python/test_systemd.py tests/python/test_gps_time.py \
		tests/python/test_firmware_vs_reference.py

# dist/beamcal_<version>_<arch>.deb from the portable release build (packaging/build-deb.sh)
package: build-release
	@packaging/build-deb.sh --build build --out dist

# the package built twice (a second version for the upgrade), installed into a throwaway root,
# --check-config and a replay as the package user, upgrade keeping an edited conffile, remove,
# purge; systemd-analyze verify and lintian where installed (tests/python/test_package.py)
test-package: build-release
	OPENBLAS_NUM_THREADS=1 BEAMCAL_BUILD=$(CURDIR)/build $(PY) -m pytest -q tests/python/test_package.py

test: test-c test-cross test-python test-fuzz test-package

demo: build-release build-python-ext
	@tools/demo.sh $(DEMO_OUT)

fuzz: setup
	@tools/fuzz.sh $(FUZZ_SECONDS)

# a few seconds per libFuzzer harness (part of make test)
test-fuzz: setup
	@tools/fuzz.sh --short

bench: build-release
	build/bin/beamcal-bench kernel

clean:
	rm -rf build build-sanitize build-gcc build-gcc-native build-cross-aarch64 build-cross-s390x out
