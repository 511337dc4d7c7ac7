/* Minimal check macros for rsd's unit tests: report file:line and keep going, so one run
 * shows every failure; main() returns check_failures() != 0. */
#pragma once
#include <stdio.h>
#include <string.h>

static int check_failed_count;

#define CHECK(cond)                                                                    \
        do {                                                                           \
                if (!(cond)) {                                                         \
                        fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
                        check_failed_count++;                                          \
                }                                                                      \
        } while (0)

#define CHECK_INT(a, b)                                                                \
        do {                                                                           \
                long long va_ = (long long)(a), vb_ = (long long)(b);                  \
                if (va_ != vb_) {                                                      \
                        fprintf(stderr, "%s:%d: CHECK failed: %s == %s (%lld != %lld)\n", \
                                __FILE__, __LINE__, #a, #b, va_, vb_);                 \
                        check_failed_count++;                                          \
                }                                                                      \
        } while (0)

#define CHECK_STR(a, b)                                                                \
        do {                                                                           \
                const char *sa_ = (a), *sb_ = (b);                                     \
                if (!sa_ || !sb_ || strcmp(sa_, sb_) != 0) {                           \
                        fprintf(stderr, "%s:%d: CHECK failed: %s == %s (\"%s\" != \"%s\")\n", \
                                __FILE__, __LINE__, #a, #b, sa_ ? sa_ : "(null)", sb_ ? sb_ : "(null)"); \
                        check_failed_count++;                                          \
                }                                                                      \
        } while (0)

static inline int check_report(const char *name) {
        if (check_failed_count)
                fprintf(stderr, "%s: %d check(s) failed\n", name, check_failed_count);
        else
                printf("%s: all checks passed\n", name);
        return check_failed_count ? 1 : 0;
}
