# Host build and test of the firmware's plain-C core (firmware/core), plus an optional RV32IMC
# cross build of the same sources (configure with -DCMAKE_TOOLCHAIN_FILE=cmake/rv32imc-elf.cmake).
# Normally driven by firmware/build_and_test.sh.
cmake_minimum_required(VERSION 3.19) # string(JSON) for the shared test vectors
project(up2s_firmware_core LANGUAGES C)

set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)

option(UP2S_HOST_TESTS "Build the host tests, the sanitizer build and the ctypes shared library" ON)
option(UP2S_SANITIZE "Build the host tests with AddressSanitizer + UBSan" ON)

set(UP2S_CORE_SOURCES
    core/up2s_protocol.c
    core/up2s_actuation.c
    core/up2s_car.c)
set(UP2S_WARNINGS -Wall -Wextra -Werror -Wpedantic -Wshadow -Wconversion -Wsign-conversion
    -Wstrict-prototypes -Wmissing-prototypes -Wcast-qual -Wundef)

if(NOT UP2S_HOST_TESTS)
  # Cross build: just the core objects in a static library (no link, no libc needed).
  add_library(up2s_core_rv32 STATIC ${UP2S_CORE_SOURCES})
  target_include_directories(up2s_core_rv32 PUBLIC core)
  target_compile_options(up2s_core_rv32 PRIVATE ${UP2S_WARNINGS} -Os -ffreestanding -fno-builtin
                         -ffunction-sections -fdata-sections)
  return()
endif()

# --- host: sanitizer build of the core for the C tests ---------------------------------------
set(UP2S_SAN_FLAGS "")
if(UP2S_SANITIZE)
  set(UP2S_SAN_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
endif()

add_library(up2s_core_san STATIC ${UP2S_CORE_SOURCES})
target_include_directories(up2s_core_san PUBLIC core)
target_compile_options(up2s_core_san PRIVATE ${UP2S_WARNINGS} ${UP2S_SAN_FLAGS} -g -O1)
target_link_options(up2s_core_san PUBLIC ${UP2S_SAN_FLAGS})

# --- host: plain shared library for Python ctypes (no sanitizer runtime to preload) -----------
add_library(up2s_core SHARED ${UP2S_CORE_SOURCES})
target_include_directories(up2s_core PUBLIC core)
target_compile_options(up2s_core PRIVATE ${UP2S_WARNINGS} -O2)
set_target_properties(up2s_core PROPERTIES LIBRARY_OUTPUT_DIRECTORY "${CMAKE_BINARY_DIR}")

# --- shared test vectors -> C header ----------------------------------------------------------
set(UP2S_VECTORS_JSON "${CMAKE_CURRENT_SOURCE_DIR}/test_vectors.json")
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS "${UP2S_VECTORS_JSON}")
include(cmake/vectors_to_header.cmake)
up2s_vectors_to_header("${UP2S_VECTORS_JSON}" "${CMAKE_BINARY_DIR}/generated/up2s_test_vectors.h")

enable_testing()
foreach(t test_protocol test_actuation test_car)
  add_executable(${t} tests/${t}.c)
  target_include_directories(${t} PRIVATE tests "${CMAKE_BINARY_DIR}/generated")
  target_compile_options(${t} PRIVATE ${UP2S_WARNINGS} ${UP2S_SAN_FLAGS} -g -O1)
  target_link_libraries(${t} PRIVATE up2s_core_san)
  add_test(NAME ${t} COMMAND ${t})
  set_tests_properties(${t} PROPERTIES TIMEOUT 30
                       ENVIRONMENT "ASAN_OPTIONS=detect_leaks=1:abort_on_error=1;UBSAN_OPTIONS=print_stacktrace=1")
endforeach()
