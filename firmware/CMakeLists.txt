# beamcal firmware: the static library `beamcal` (every src/*.c plus one object per kernel path),
# the apps and the fuzz harnesses.
option(BEAMCAL_NATIVE "compile the library (not its kernel paths, which have their own targets) and the apps with -march=native" OFF)
if(BEAMCAL_FUZZ)
  add_compile_options(-fsanitize=fuzzer-no-link)
endif()
string(TOUPPER "${CMAKE_BUILD_TYPE}" BEAMCAL_BUILD_TYPE_UPPER)

# The correction kernel (src/kernel/bc_kernel_path.c) is compiled once per path with that
# path's target flags; bc_kernel_init picks one at run time by CPU feature detection
# (src/bc_correct.c). "generic" is the portable C source for the baseline target of the build.
# BEAMCAL_KERNEL_PATHS: name;kind;enum;flags... per path (kind: 1 generic 2 avx2 3 avx512 4 neon)
set(BEAMCAL_X86_64_V3 -mavx2 -mfma -mbmi -mbmi2 -mpopcnt)
set(BEAMCAL_X86_64_V4 ${BEAMCAL_X86_64_V3} -mavx512f -mavx512bw -mavx512vl -mavx512dq -mavx512cd)
set(BEAMCAL_KERNEL_PATHS generic)
set(BEAMCAL_PATH_generic 1 GENERIC)
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$" AND CMAKE_SIZEOF_VOID_P EQUAL 8)
  list(APPEND BEAMCAL_KERNEL_PATHS avx2 avx512 avx512vbmi2)
  set(BEAMCAL_PATH_avx2 2 AVX2 ${BEAMCAL_X86_64_V3})
  set(BEAMCAL_PATH_avx512 3 AVX512 ${BEAMCAL_X86_64_V4})
  set(BEAMCAL_PATH_avx512vbmi2 3 AVX512_VBMI2 ${BEAMCAL_X86_64_V4} -mavx512vbmi2)
elseif(CMAKE_SYSTEM_PROCESSOR MATCHES "^(aarch64|arm64|ARM64)$" AND CMAKE_C_BYTE_ORDER STREQUAL "LITTLE_ENDIAN")
  list(APPEND BEAMCAL_KERNEL_PATHS neon)
  set(BEAMCAL_PATH_neon 4 NEON)
endif()
set(BEAMCAL_KERNEL_OBJECTS)
set(BEAMCAL_HAVE_PATHS)
foreach(path ${BEAMCAL_KERNEL_PATHS})
  list(GET BEAMCAL_PATH_${path} 0 kind)
  list(GET BEAMCAL_PATH_${path} 1 enum)
  set(flags ${BEAMCAL_PATH_${path}})
  list(REMOVE_AT flags 0 1)
  # one source name per path, so that the objects in libbeamcal.a have distinct names
  file(CONFIGURE OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/kernel/bc_kernel_${path}.c
       CONTENT "/* generated: the ${path} kernel path */\n#include \"kernel/bc_kernel_path.c\"\n")
  add_library(beamcal_kernel_${path} OBJECT ${CMAKE_CURRENT_BINARY_DIR}/kernel/bc_kernel_${path}.c)
  target_include_directories(beamcal_kernel_${path} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/include
                                                            ${CMAKE_CURRENT_SOURCE_DIR}/src)
  target_compile_definitions(beamcal_kernel_${path} PRIVATE
    BC_PATH_SUFFIX=${path} BC_PATH_KIND=${kind} BC_PATH_ENUM=${enum})
  target_compile_options(beamcal_kernel_${path} PRIVATE -ffp-contract=off ${flags})
  set_target_properties(beamcal_kernel_${path} PROPERTIES POSITION_INDEPENDENT_CODE ON)
  list(APPEND BEAMCAL_KERNEL_OBJECTS $<TARGET_OBJECTS:beamcal_kernel_${path}>)
  string(TOUPPER ${path} upper)
  list(APPEND BEAMCAL_HAVE_PATHS BC_HAVE_PATH_${upper})
endforeach()
message(STATUS "beamcal kernel paths: ${BEAMCAL_KERNEL_PATHS}")
set(BEAMCAL_KERNEL_PATHS ${BEAMCAL_KERNEL_PATHS} PARENT_SCOPE)

# The library in two parts: the freestanding core (tables, packets, the kernel, the point
# stream, CAN frame encoding: no file or socket I/O, no libpcap) and the POSIX part (the pcap
# reader on libpcap, SocketCAN). `beamcal_core` is the core alone (what the cross builds test),
# `beamcal` the whole library (core + POSIX), libbeamcal.a. A new src/*.c goes into one list.
set(BEAMCAL_SRC ${CMAKE_CURRENT_SOURCE_DIR}/src)
set(BEAMCAL_CORE_SOURCES ${BEAMCAL_SRC}/bc_can.c ${BEAMCAL_SRC}/bc_correct.c ${BEAMCAL_SRC}/bc_crc.c
    ${BEAMCAL_SRC}/bc_error.c ${BEAMCAL_SRC}/bc_packet.c ${BEAMCAL_SRC}/bc_stream.c
    ${BEAMCAL_SRC}/bc_table.c)
set(BEAMCAL_POSIX_SOURCES ${BEAMCAL_SRC}/bc_can_socketcan.c)
if(BEAMCAL_PCAP)
  list(APPEND BEAMCAL_POSIX_SOURCES ${BEAMCAL_SRC}/bc_pcap_reader.c)
endif()
file(GLOB BEAMCAL_ALL_SOURCES CONFIGURE_DEPENDS ${BEAMCAL_SRC}/*.c)
foreach(src ${BEAMCAL_ALL_SOURCES})
  if(NOT src IN_LIST BEAMCAL_CORE_SOURCES AND NOT src IN_LIST BEAMCAL_POSIX_SOURCES
     AND NOT src STREQUAL ${BEAMCAL_SRC}/bc_pcap_reader.c)
    message(FATAL_ERROR "${src}: add it to BEAMCAL_CORE_SOURCES or BEAMCAL_POSIX_SOURCES")
  endif()
endforeach()

# Compile options per target, none PUBLIC: the encoder angle epsilon is defined in binary32
# without fused multiply-add (protocol/sensor-packet.md), so the library is compiled without
# contraction; that is the library's business, not its users'.
add_library(beamcal_core_objects OBJECT ${BEAMCAL_CORE_SOURCES})
add_library(beamcal_posix_objects OBJECT ${BEAMCAL_POSIX_SOURCES})
foreach(t beamcal_core_objects beamcal_posix_objects)
  # position-independent, so that a Python extension (a shared object) can link libbeamcal.a
  set_target_properties(${t} PROPERTIES POSITION_INDEPENDENT_CODE ON)
  target_include_directories(${t} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/include ${BEAMCAL_SRC})
  target_compile_options(${t} PRIVATE -ffp-contract=off)
  if(BEAMCAL_NATIVE)
    target_compile_options(${t} PRIVATE -march=native)
  endif()
endforeach()
target_compile_definitions(beamcal_core_objects PRIVATE ${BEAMCAL_HAVE_PATHS})
if(BEAMCAL_PCAP)
  target_link_libraries(beamcal_posix_objects PRIVATE PkgConfig::PCAP)
endif()

add_library(beamcal_core STATIC $<TARGET_OBJECTS:beamcal_core_objects> ${BEAMCAL_KERNEL_OBJECTS})
add_library(beamcal STATIC $<TARGET_OBJECTS:beamcal_core_objects> ${BEAMCAL_KERNEL_OBJECTS}
                           $<TARGET_OBJECTS:beamcal_posix_objects>)
foreach(t beamcal_core beamcal)
  set_target_properties(${t} PROPERTIES POSITION_INDEPENDENT_CODE ON)
  target_include_directories(${t} PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
  target_link_libraries(${t} PUBLIC m)
endforeach()
if(BEAMCAL_PCAP)
  target_link_libraries(beamcal PUBLIC PkgConfig::PCAP)
endif()
if(BEAMCAL_NATIVE)
  set(BEAMCAL_ARCH_FLAG " -march=native")
endif()

if(NOT BEAMCAL_PCAP)
  return()  # the apps read and write pcap files
endif()

set(BEAMCAL_APPS ${CMAKE_CURRENT_SOURCE_DIR}/apps)
add_executable(beamcal-correct ${BEAMCAL_APPS}/beamcal-correct.c)
target_link_libraries(beamcal-correct PRIVATE beamcal)

file(GLOB BEAMCAL_BENCH_SOURCES CONFIGURE_DEPENDS ${BEAMCAL_APPS}/bench_*.c)
add_executable(beamcal-bench ${BEAMCAL_BENCH_SOURCES} ${BEAMCAL_APPS}/cpu_model.c ${BEAMCAL_APPS}/udp_addr.c)
target_include_directories(beamcal-bench PRIVATE ${BEAMCAL_APPS})
string(STRIP "${CMAKE_C_FLAGS} ${CMAKE_C_FLAGS_${BEAMCAL_BUILD_TYPE_UPPER}} -ffp-contract=off${BEAMCAL_ARCH_FLAG}" BEAMCAL_FLAGS_STRING)
target_compile_definitions(beamcal-bench PRIVATE
  BEAMCAL_SOURCE_DIR="${CMAKE_SOURCE_DIR}"
  BEAMCAL_C_COMPILER="${CMAKE_C_COMPILER_ID} ${CMAKE_C_COMPILER_VERSION}"
  BEAMCAL_C_FLAGS="${BEAMCAL_FLAGS_STRING}")
find_package(Threads REQUIRED)
target_link_libraries(beamcal-bench PRIVATE beamcal Threads::Threads)

file(GLOB BEAMCALD_SOURCES CONFIGURE_DEPENDS ${BEAMCAL_APPS}/beamcald/*.c)
add_executable(beamcald ${BEAMCALD_SOURCES} ${BEAMCAL_APPS}/udp_addr.c ${BEAMCAL_APPS}/cpu_model.c)
target_include_directories(beamcald PRIVATE ${BEAMCAL_APPS}/beamcald ${BEAMCAL_APPS})
target_link_libraries(beamcald PRIVATE beamcal Threads::Threads)

add_executable(beamcal-replay ${BEAMCAL_APPS}/beamcal-replay.c ${BEAMCAL_APPS}/udp_addr.c)
target_include_directories(beamcal-replay PRIVATE ${BEAMCAL_APPS})
target_link_libraries(beamcal-replay PRIVATE beamcal)

# CAN status frames of the C encoder as candump lines (tests/python/test_can_dbc.py)
add_executable(beamcal-can-dump ${BEAMCAL_APPS}/beamcal-can-dump.c)
target_link_libraries(beamcal-can-dump PRIVATE beamcal)

if(BEAMCAL_NATIVE)
  foreach(app beamcal-correct beamcal-bench beamcald beamcal-replay beamcal-can-dump)
    target_compile_options(${app} PRIVATE -march=native)
  endforeach()
endif()

if(BEAMCAL_FUZZ)
  if(NOT CMAKE_C_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "BEAMCAL_FUZZ=ON needs clang (libFuzzer)")
  endif()
  file(GLOB BEAMCAL_FUZZERS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/fuzz_*.c)
  foreach(src ${BEAMCAL_FUZZERS})
    get_filename_component(name ${src} NAME_WE)
    add_executable(${name} ${src})
    target_compile_options(${name} PRIVATE -fsanitize=fuzzer)
    target_link_options(${name} PRIVATE -fsanitize=fuzzer)
    target_link_libraries(${name} PRIVATE beamcal)
  endforeach()
endif()

# The calibration health monitor (C++17 + Eigen, C API bc_monitor.h) and beamcal-monitor
if(BEAMCAL_MONITOR)
  add_subdirectory(monitor)
endif()
