"""BLE actuation: the command link to the ESP32-C3 cars (link.py), an in-memory fake car (fake.py)
and the ctypes binding to the firmware core (core_ffi.py). See firmware/PROTOCOL.md."""
