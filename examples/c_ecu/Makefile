# The example ECU: `make` builds ./acc_ecu with the system's C compiler (POSIX, libm only).
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra

acc_ecu: acc_ecu.c
	$(CC) $(CFLAGS) -o $@ acc_ecu.c -lm

clean:
	rm -f acc_ecu

.PHONY: clean
