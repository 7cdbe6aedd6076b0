/* A very slow disk, for tests/trouble.rs: preloaded into the daemon (LD_PRELOAD), it makes every
 * write to a file under one of the directories in $SLOW_IO_DIRS (':'-separated) take
 * $SLOW_IO_WRITE_MS milliseconds more, and every fsync/fdatasync $SLOW_IO_SYNC_MS; everything
 * else (sockets, pipes, other files) goes straight through. Each slowed call's file is
 * appended to $SLOW_IO_LOG (the test's proof that the daemon's logs were the ones slowed). The kernel here has no way to slow
 * one directory for an unprivileged user (no cgroup I/O throttling, no dm-delay), so the
 * process's own calls are slowed, on the thread that makes them, as a stalled disk would. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>
#include <sys/uio.h>
#include <time.h>
#include <unistd.h>

static ssize_t (*real_write)(int, const void *, size_t);

static void note(const char *path) {
    const char *log = getenv("SLOW_IO_LOG");
    if (!log || !real_write) return;
    int fd = open(log, O_WRONLY | O_APPEND | O_CREAT | O_CLOEXEC, 0644);
    if (fd < 0) return;
    char line[4200];
    int n = snprintf(line, sizeof line, "%s\n", path);
    if (n > 0) real_write(fd, line, (size_t)n < sizeof line ? (size_t)n : sizeof line - 1);
    close(fd);
}

static void pause_ms(const char *var) {
    const char *v = getenv(var);
    long ms = v ? atol(v) : 0;
    if (ms <= 0) return;
    struct timespec ts = {ms / 1000, (ms % 1000) * 1000000L};
    while (nanosleep(&ts, &ts) != 0) {
    }
}

/* Whether `fd` is a file under one of $SLOW_IO_DIRS. */
static int slow(int fd) {
    const char *dirs = getenv("SLOW_IO_DIRS");
    if (!dirs || !*dirs) return 0;
    char link[64], path[4096];
    snprintf(link, sizeof link, "/proc/self/fd/%d", fd);
    ssize_t n = readlink(link, path, sizeof path - 1);
    if (n <= 0) return 0;
    path[n] = 0;
    for (const char *d = dirs; *d;) {
        const char *end = strchr(d, ':');
        size_t len = end ? (size_t)(end - d) : strlen(d);
        if (len > 0 && strncmp(path, d, len) == 0 && (path[len] == '/' || path[len] == 0)) {
            note(path);
            return 1;
        }
        if (!end) break;
        d = end + 1;
    }
    return 0;
}

#define REAL(name, ret, ...)                                                       \
    static ret (*real_##name)(__VA_ARGS__);                                        \
    if (!real_##name) real_##name = (ret(*)(__VA_ARGS__))dlsym(RTLD_NEXT, #name)

ssize_t write(int fd, const void *buf, size_t count) {
    if (!real_write) real_write = (ssize_t(*)(int, const void *, size_t))dlsym(RTLD_NEXT, "write");
    if (slow(fd)) pause_ms("SLOW_IO_WRITE_MS");
    return real_write(fd, buf, count);
}

ssize_t writev(int fd, const struct iovec *iov, int n) {
    REAL(writev, ssize_t, int, const struct iovec *, int);
    if (slow(fd)) pause_ms("SLOW_IO_WRITE_MS");
    return real_writev(fd, iov, n);
}

ssize_t pwrite64(int fd, const void *buf, size_t count, off_t at) {
    REAL(pwrite64, ssize_t, int, const void *, size_t, off_t);
    if (slow(fd)) pause_ms("SLOW_IO_WRITE_MS");
    return real_pwrite64(fd, buf, count, at);
}

int fsync(int fd) {
    REAL(fsync, int, int);
    if (slow(fd)) pause_ms("SLOW_IO_SYNC_MS");
    return real_fsync(fd);
}

int fdatasync(int fd) {
    REAL(fdatasync, int, int);
    if (slow(fd)) pause_ms("SLOW_IO_SYNC_MS");
    return real_fdatasync(fd);
}
