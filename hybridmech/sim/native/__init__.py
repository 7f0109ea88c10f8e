"""The generator's hot path in C: ``fieldbus.c`` (structs in ``fieldbus.h``) and its ctypes
binding ``fieldbus.py``, which builds it on first use and checks its struct layouts at load."""
