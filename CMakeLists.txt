cmake_minimum_required(VERSION 3.20)
project(beamcal C)

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)

set(BEAMCAL_SANITIZE "" CACHE STRING "comma-separated -fsanitize= list (empty: none)")
option(BEAMCAL_FUZZ "build libFuzzer harnesses (clang)" OFF)

add_compile_options(-Wall -Wextra -Werror -Wshadow -Wstrict-prototypes -Wmissing-prototypes)
if(BEAMCAL_SANITIZE)
  add_compile_options(-fsanitize=${BEAMCAL_SANITIZE} -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=${BEAMCAL_SANITIZE})
endif()

find_package(PkgConfig REQUIRED)
pkg_check_modules(PCAP REQUIRED IMPORTED_TARGET libpcap)
pkg_check_modules(CMOCKA REQUIRED IMPORTED_TARGET cmocka)

add_subdirectory(firmware)
enable_testing()
add_subdirectory(tests/c)
