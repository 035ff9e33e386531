/* Minimal assertion helpers for the host tests: count failures, print file:line and values. */
#ifndef UP2S_CHECK_H
#define UP2S_CHECK_H

#include <stdio.h>

static int g_failures = 0;
static int g_checks = 0;

#define CHECK(cond)                                                                     \
    do {                                                                                \
        ++g_checks;                                                                     \
        if (!(cond)) {                                                                  \
            ++g_failures;                                                               \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond);    \
        }                                                                               \
    } while (0)

#define CHECK_EQ(a, b)                                                                  \
    do {                                                                                \
        ++g_checks;                                                                     \
        long long va_ = (long long)(a), vb_ = (long long)(b);                           \
        if (va_ != vb_) {                                                               \
            ++g_failures;                                                               \
            fprintf(stderr, "%s:%d: CHECK_EQ failed: %s == %s (%lld != %lld)\n", __FILE__, \
                    __LINE__, #a, #b, va_, vb_);                                        \
        }                                                                               \
    } while (0)

/* Same as CHECK_EQ but names the vector being checked. */
#define CHECK_EQ_V(name, a, b)                                                          \
    do {                                                                                \
        ++g_checks;                                                                     \
        long long va_ = (long long)(a), vb_ = (long long)(b);                           \
        if (va_ != vb_) {                                                               \
            ++g_failures;                                                               \
            fprintf(stderr, "%s:%d: [%s] %s == %s (%lld != %lld)\n", __FILE__, __LINE__, \
                    (name), #a, #b, va_, vb_);                                          \
        }                                                                               \
    } while (0)

static int check_report(const char *suite)
{
    printf("%s: %d checks, %d failures\n", suite, g_checks, g_failures);
    return g_failures == 0 ? 0 : 1;
}

#endif
