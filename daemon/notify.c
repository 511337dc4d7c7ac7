#include "daemon/notify.h"

#include <errno.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

int rsd_notify(const char *state) {
        const char *path = getenv("NOTIFY_SOCKET");
        if (!path || !*path)
                return 0;
        size_t n = strlen(path);
        struct sockaddr_un sa = {.sun_family = AF_UNIX};
        if (n >= sizeof(sa.sun_path) || (path[0] != '/' && path[0] != '@'))
                return -EINVAL;
        memcpy(sa.sun_path, path, n);
        if (path[0] == '@')
                sa.sun_path[0] = 0;   /* abstract namespace */
        int fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
        if (fd < 0)
                return -errno;
        socklen_t len = (socklen_t)(offsetof(struct sockaddr_un, sun_path) + n);
        ssize_t k = sendto(fd, state, strlen(state), MSG_NOSIGNAL, (struct sockaddr *)&sa, len);
        int r = k < 0 ? -errno : 1;
        close(fd);
        return r;
}

unsigned long long rsd_watchdog_usec(void) {
        const char *u = getenv("WATCHDOG_USEC"), *pid = getenv("WATCHDOG_PID");
        if (!u)
                return 0;
        if (pid && strtol(pid, NULL, 10) != (long)getpid())
                return 0;
        return strtoull(u, NULL, 10);
}
