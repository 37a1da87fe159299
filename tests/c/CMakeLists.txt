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
