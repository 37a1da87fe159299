# One ctest per tests/c/test_*.c, each linked with cmocka and the beamcal library.
file(GLOB BEAMCAL_C_TESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.c)
foreach(src ${BEAMCAL_C_TESTS})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE beamcal PkgConfig::CMOCKA m)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  target_compile_definitions(${name} PRIVATE
    BEAMCAL_VECTORS_DIR="${CMAKE_SOURCE_DIR}/protocol/vectors"
    BEAMCAL_SOURCE_DIR="${CMAKE_SOURCE_DIR}"
    BEAMCAL_BINARY_DIR="${CMAKE_BINARY_DIR}")
  set_target_properties(${name} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/tests)
  add_test(NAME c.${name} COMMAND ${name})
  set_tests_properties(c.${name} PROPERTIES TIMEOUT 300)
endforeach()
