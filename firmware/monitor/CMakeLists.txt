# The calibration health monitor: C++17 + Eigen behind the C API include/beamcal/bc_monitor.h
# (libbeamcal_monitor.a), and the offline tool beamcal-monitor (firmware/apps/beamcal-monitor.c).
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(Threads REQUIRED)
add_library(beamcal_monitor STATIC ${CMAKE_CURRENT_SOURCE_DIR}/src/bc_monitor.cpp)
target_include_directories(beamcal_monitor PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                           PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(beamcal_monitor PUBLIC beamcal Threads::Threads PRIVATE Eigen3::Eigen)
set_target_properties(beamcal_monitor PROPERTIES POSITION_INDEPENDENT_CODE ON CXX_STANDARD 17
                      CXX_STANDARD_REQUIRED ON CXX_EXTENSIONS OFF)
if(BEAMCAL_NATIVE)
  target_compile_options(beamcal_monitor PRIVATE -march=native)
endif()

if(BEAMCAL_PCAP)
  add_executable(beamcal-monitor ${CMAKE_CURRENT_SOURCE_DIR}/../apps/beamcal-monitor.c)
  target_link_libraries(beamcal-monitor PRIVATE beamcal_monitor beamcal)
  set_target_properties(beamcal-monitor PROPERTIES LINKER_LANGUAGE CXX)
endif()

# The same library as a shared object for the Python tests (ctypes: tests/python/test_monitor.py)
add_library(beamcal_monitor_shared SHARED ${CMAKE_CURRENT_SOURCE_DIR}/src/bc_monitor.cpp)
target_include_directories(beamcal_monitor_shared PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/include
                                                          ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(beamcal_monitor_shared PRIVATE beamcal Eigen3::Eigen Threads::Threads)
set_target_properties(beamcal_monitor_shared PROPERTIES OUTPUT_NAME beamcal_monitor
                      LIBRARY_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/lib CXX_STANDARD 17)

# Eigen at -O0 is one to two orders of magnitude slower (every coefficient access a call), so
# the Debug (sanitizer) build compiles the monitor at -O1: ASan and UBSan instrument it the same
if(CMAKE_BUILD_TYPE STREQUAL "Debug")
  target_compile_options(beamcal_monitor PRIVATE -O1)
  target_compile_options(beamcal_monitor_shared PRIVATE -O1)
endif()

# beamcald runs the monitor (firmware/apps/beamcald/monitor_hook.c; off unless BEAMCALD_MONITOR is
# set): linked here, where the library is defined (beamcald is defined before this directory)
if(TARGET beamcald)
  target_link_libraries(beamcald PRIVATE beamcal_monitor)
  target_compile_definitions(beamcald PRIVATE BEAMCALD_MONITOR=1)
  set_target_properties(beamcald PROPERTIES LINKER_LANGUAGE CXX)
endif()
