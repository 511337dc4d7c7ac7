/* The harness's control socket, from a test program running under it: one command line
 * ("fault err 2", "unplug", ...) to $RSD_USBEMU_CONTROL, its one-line answer back. */
#pragma once
#include <stddef.h>

/* 0 when the harness answered "usbemu: ok"; -ENOENT without the variable, -errno or -EIO.
 * reply (n bytes, NUL-terminated) gets the answer when given. */
int rsd_usbemu_command(const char *cmd, char *reply, size_t n);
