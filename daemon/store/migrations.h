/* The schema migrations embedded from schema/NNN-*.sql (generated schema.c). */
#pragma once

typedef struct rsd_migration {
        int version;
        const char *name;
        const char *sql;
} rsd_migration;

extern const rsd_migration rsd_migrations[];
extern const int rsd_migrations_count;
