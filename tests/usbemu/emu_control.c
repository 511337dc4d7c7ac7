#include "emu_control.h"

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

int rsd_usbemu_command(const char *cmd, char *reply, size_t n) {
        const char *path = getenv("RSD_USBEMU_CONTROL");
        struct sockaddr_un a = { .sun_family = AF_UNIX };
        char buf[512];
        size_t got = 0;
        int fd;

        if (!reply || n == 0) {
                reply = buf;
                n = sizeof(buf);
        }
        reply[0] = 0;
        if (!path || strlen(path) >= sizeof(a.sun_path))
                return -ENOENT;
        snprintf(a.sun_path, sizeof(a.sun_path), "%s", path);
        fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
        if (fd < 0 || connect(fd, (struct sockaddr *) &a, sizeof(a)) < 0) {
                int e = -errno;
                if (fd >= 0)
                        close(fd);
                return e;
        }
        if (write(fd, cmd, strlen(cmd)) < 0 || write(fd, "\n", 1) < 0) {
                close(fd);
                return -EIO;
        }
        shutdown(fd, SHUT_WR);
        for (;;) {
                ssize_t k = read(fd, reply + got, n - 1 - got);
                if (k <= 0)
                        break;
                got += (size_t) k;
                if (got + 1 >= n || memchr(reply, '\n', got))
                        break;
        }
        reply[got] = 0;
        close(fd);
        return strncmp(reply, "usbemu: ok", 10) == 0 ? 0 : -EIO;
}
