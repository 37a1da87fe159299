# One ctest per tests/c/test_*.c and kernel path (c.<path>.<test>), each linked with cmocka and
# the beamcal library and run with BEAMCAL_KERNEL_PATH=<path>: every path the library has for
# this architecture is tested on every build; a path the CPU cannot run exits 77 before main
# (bc_test_path.c), which ctest reports as skipped, not passed.
file(GLOB BEAMCAL_C_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.c)
if(NOT BEAMCAL_PCAP)  # no pcap reader, no apps: the golden vectors from their .bin files
  list(REMOVE_ITEM BEAMCAL_C_TESTS ${CMAKE_CURRENT_SOURCE_DIR}/test_pcap_reader.c
                                   ${CMAKE_CURRENT_SOURCE_DIR}/test_beamcal_correct.c)
endif()
if(NOT TARGET beamcal_monitor)  # the health monitor's tests need its library (BEAMCAL_MONITOR)
  list(FILTER BEAMCAL_C_TESTS EXCLUDE REGEX "/test_monitor[^/]*\\.c$")
endif()
# test_kernel_emulated.c is not a per-path test: built once with the emulated paths, below
list(FILTER BEAMCAL_C_TESTS EXCLUDE REGEX "/test_kernel_emulated\\.c$")
add_library(bc_test_path OBJECT ${CMAKE_CURRENT_SOURCE_DIR}/bc_test_path.c)
target_link_libraries(bc_test_path PRIVATE beamcal)
foreach(src ${BEAMCAL_C_TESTS})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src} $<TARGET_OBJECTS:bc_test_path>)
  target_link_libraries(${name} PRIVATE beamcal ${BEAMCAL_CMOCKA} m)
  if(name MATCHES "^test_monitor")
    target_link_libraries(${name} PRIVATE beamcal_monitor)
  endif()
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  # the tests compute their float references without contraction, like the library
  target_compile_options(${name} PRIVATE -ffp-contract=off)
  if(NOT BEAMCAL_PCAP)
    target_compile_definitions(${name} PRIVATE BEAMCAL_NO_PCAP)
  endif()
  target_compile_definitions(${name} PRIVATE
    BEAMCAL_VECTORS_DIR="${CMAKE_SOURCE_DIR}/protocol/vectors"
    BEAMCAL_SOURCE_DIR="${CMAKE_SOURCE_DIR}"
    BEAMCAL_BINARY_DIR="${CMAKE_BINARY_DIR}")
  set_target_properties(${name} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/tests)
  foreach(path ${BEAMCAL_KERNEL_PATHS})
    add_test(NAME c.${path}.${name} COMMAND ${name})
    # RESOURCE_LOCK: the runs of one test on different paths share its scratch files
    set_tests_properties(c.${path}.${name} PROPERTIES TIMEOUT 300 SKIP_RETURN_CODE 77
                         ENVIRONMENT BEAMCAL_KERNEL_PATH=${path} LABELS "kernel-${path}"
                         RESOURCE_LOCK ${name})
  endforeach()
endforeach()

# The avx512 and avx512vbmi2 kernel paths emulated, for a test only (docs/design.md, "Firmware
# kernel"): firmware/src/kernel/bc_kernel_path.c compiled once more per path for the build's
# baseline target with SIMD Everywhere (libsimde-dev, header-only) in place of <immintrin.h>
# (BC_KERNEL_EMULATE_X86; emulated/bc_simde_shim.h adds what SIMDe 0.7.4 lacks), so that the
# AVX-512 code runs on CPUs without AVX-512: x86-64, and aarch64 through SIMDe's NEON code. These
# objects are linked into test_kernel_emulated only, never into libbeamcal.a or the dispatch; it
# compares them with the generic path (c.avx512-emulated.test_kernel_emulated, ...).
# Little-endian only (the kernel reads the interleaved cos|sin table as floats).
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64|aarch64|arm64|ARM64)$" AND
   CMAKE_SIZEOF_VOID_P EQUAL 8 AND CMAKE_C_BYTE_ORDER STREQUAL "LITTLE_ENDIAN")
  option(BEAMCAL_EMULATED_AVX512 "test the avx512 kernel paths emulated with SIMDe (libsimde-dev)" ON)
endif()
if(BEAMCAL_EMULATED_AVX512)
  find_path(BEAMCAL_SIMDE_INCLUDE simde/x86/avx512.h)
  if(NOT BEAMCAL_SIMDE_INCLUDE)
    message(FATAL_ERROR "simde/x86/avx512.h not found: apt-get install libsimde-dev (tools/setup.sh), "
                        "or -DBEAMCAL_EMULATED_AVX512=OFF")
  endif()
  # only simde/ on the include path (a cross build must not see the host's other headers)
  set(BEAMCAL_SIMDE_STAGE ${CMAKE_CURRENT_BINARY_DIR}/simde-include)
  file(MAKE_DIRECTORY ${BEAMCAL_SIMDE_STAGE})
  file(CREATE_LINK ${BEAMCAL_SIMDE_INCLUDE}/simde ${BEAMCAL_SIMDE_STAGE}/simde SYMBOLIC)
  set(BEAMCAL_EMULATED_OBJECTS)
  foreach(path avx512 avx512vbmi2)
    string(TOUPPER ${path} enum)
    if(path STREQUAL "avx512vbmi2")
      set(enum AVX512_VBMI2)
    endif()
    set(t bc_kernel_${path}_emulated)
    add_library(${t} OBJECT ${CMAKE_SOURCE_DIR}/firmware/src/kernel/bc_kernel_path.c)
    target_include_directories(${t} PRIVATE ${CMAKE_SOURCE_DIR}/firmware/include
                               ${CMAKE_SOURCE_DIR}/firmware/src ${CMAKE_CURRENT_SOURCE_DIR}/emulated)
    target_include_directories(${t} SYSTEM PRIVATE ${BEAMCAL_SIMDE_STAGE})
    target_compile_definitions(${t} PRIVATE BC_PATH_SUFFIX=${path}_emulated BC_PATH_KIND=3
                               BC_PATH_ENUM=${enum} BC_KERNEL_EMULATE_X86)
    if(path STREQUAL "avx512vbmi2")
      target_compile_definitions(${t} PRIVATE BC_KERNEL_EMULATE_VBMI2)
    endif()
    # the same -ffp-contract=off as the real paths, none of their target flags; SIMDe's 512-bit
    # vector types passed by value inside the object (clang: -Wpsabi without avx512f)
    target_compile_options(${t} PRIVATE -ffp-contract=off -Wno-psabi)
    list(APPEND BEAMCAL_EMULATED_OBJECTS $<TARGET_OBJECTS:${t}>)
  endforeach()
  add_executable(test_kernel_emulated ${CMAKE_CURRENT_SOURCE_DIR}/test_kernel_emulated.c
                 ${BEAMCAL_EMULATED_OBJECTS})
  target_link_libraries(test_kernel_emulated PRIVATE beamcal_core ${BEAMCAL_CMOCKA} m)
  target_include_directories(test_kernel_emulated PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}
                             ${CMAKE_SOURCE_DIR}/firmware/src ${CMAKE_CURRENT_SOURCE_DIR}/emulated)
  target_include_directories(test_kernel_emulated SYSTEM PRIVATE ${BEAMCAL_SIMDE_STAGE})
  target_compile_options(test_kernel_emulated PRIVATE -ffp-contract=off -Wno-psabi)
  set_target_properties(test_kernel_emulated PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/tests)
  foreach(path avx512 avx512vbmi2)
    add_test(NAME c.${path}-emulated.test_kernel_emulated COMMAND test_kernel_emulated ${path})
    set_tests_properties(c.${path}-emulated.test_kernel_emulated PROPERTIES TIMEOUT 300
                         LABELS "kernel-${path}-emulated")
  endforeach()
endif()
