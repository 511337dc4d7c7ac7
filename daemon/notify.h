/* The sd_notify protocol without libsystemd: one datagram to $NOTIFY_SOCKET. */
#pragma once

/* Sends state ("READY=1", "STATUS=...") if $NOTIFY_SOCKET is set. Returns 1 when sent,
 * 0 when there is no notify socket, negative errno on failure. */
int rsd_notify(const char *state);
/* The watchdog interval in µs from $WATCHDOG_USEC (0 if unset or not meant for us). */
unsigned long long rsd_watchdog_usec(void);
