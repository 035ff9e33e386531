# Toolchain file: compile the core for the ESP32-C3's RV32IMC with Debian's bare-metal
# riscv64-unknown-elf-gcc (multi-arch: -march/-mabi select 32-bit). Compile only, no linking.
set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR riscv32)
set(CMAKE_C_COMPILER riscv64-unknown-elf-gcc)
set(CMAKE_AR riscv64-unknown-elf-ar)
set(CMAKE_RANLIB riscv64-unknown-elf-ranlib)
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY) # no libc/crt0 to link a test program against
set(CMAKE_C_FLAGS_INIT "-march=rv32imc -mabi=ilp32")
