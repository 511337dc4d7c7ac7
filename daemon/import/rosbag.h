/* Reader of ROS bag 2.0 files (the container RealSense Viewer and librealsense's recorder
 * write): bag header, chunks (compression "none", "lz4", "bz2"), connection, message data,
 * index data and chunk info records.
 *
 * Messages are returned in file order, one chunk in memory at a time, so memory stays bounded
 * by the largest chunk (RSD_BAG_MAX_CHUNK). Indexed bags (a closed recording) have every
 * connection known after rsd_bag_open(); for an unindexed bag (index_pos 0: the recorder died)
 * connections are discovered while iterating.
 *
 * Every function that can fail returns 0 (or a count) on success and a negative errno, and
 * writes a message naming the file and the problem into the caller's err buffer:
 *   -EBADMSG  not a bag, corrupt record or compressed data
 *   -ENODATA  truncated file, chunk or record ("truncated at byte N")
 *   -EPROTONOSUPPORT  unsupported bag version or compression
 *   -EFBIG    a record or chunk larger than the limits below
 *   -ENOMEM, or the errno of open/read. */
#pragma once
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define RSD_BAG_ERR_MAX 512                      /* a good size for the err buffers */
#define RSD_BAG_MAX_CHUNK (512u * 1024 * 1024)   /* compressed or uncompressed chunk, or record */
#define RSD_BAG_MAX_HEADER (1024u * 1024)        /* record header */
#define RSD_BAG_MAX_CONNECTIONS 100000u
#define RSD_BAG_MAX_CHUNKS 10000000u

typedef struct rsd_bag rsd_bag;

typedef struct rsd_bag_connection {
        uint32_t id;                  /* "conn" in the records */
        char *topic;                  /* all NUL-terminated, never NULL ("" when absent) */
        char *type;                   /* "sensor_msgs/Image" */
        char *md5sum;
        char *message_definition;
        char *callerid;
        bool latching;
        uint64_t message_count;       /* from the chunk infos; 0 for an unindexed bag */
} rsd_bag_connection;

typedef struct rsd_bag_message {
        const rsd_bag_connection *conn;
        uint32_t sec, nsec;           /* the record's time */
        uint64_t time_ns;             /* sec * 1e9 + nsec */
        const uint8_t *data;          /* serialized message; valid until the next rsd_bag_next() */
        size_t len;
        uint64_t offset;              /* of the record: file offset, or offset in the
                                       * uncompressed chunk when in_chunk */
        bool in_chunk;
} rsd_bag_message;

typedef struct rsd_bag_chunk_info {
        uint64_t pos;                 /* file offset of the chunk record */
        uint32_t start_sec, start_nsec, end_sec, end_nsec;
        uint32_t message_count;       /* sum over its connections */
} rsd_bag_chunk_info;

/* Open a bag file and read its header and (when present) its index section. */
int rsd_bag_open(const char *path, rsd_bag **ret, char *err, size_t errlen);
/* The same over a buffer that must outlive the bag; name is used in messages. */
int rsd_bag_open_buffer(const void *data, size_t len, const char *name, rsd_bag **ret,
                        char *err, size_t errlen);
void rsd_bag_close(rsd_bag *bag);

const char *rsd_bag_name(const rsd_bag *bag);
uint64_t rsd_bag_size(const rsd_bag *bag);
bool rsd_bag_indexed(const rsd_bag *bag);

/* Connections in id order. Pointers stay valid until rsd_bag_close(). */
size_t rsd_bag_n_connections(const rsd_bag *bag);
const rsd_bag_connection *rsd_bag_connection_at(const rsd_bag *bag, size_t i);
const rsd_bag_connection *rsd_bag_connection_by_id(const rsd_bag *bag, uint32_t id);
const rsd_bag_connection *rsd_bag_find_topic(const rsd_bag *bag, const char *topic);

/* Chunk infos of an indexed bag, in file order (0 of them when unindexed). */
size_t rsd_bag_n_chunks(const rsd_bag *bag);
const rsd_bag_chunk_info *rsd_bag_chunk_at(const rsd_bag *bag, size_t i);

/* Next message in file order: 1 with *msg filled, 0 at the end, negative on error (the bag
 * then stays failed: every further call returns the same error). */
int rsd_bag_next(rsd_bag *bag, rsd_bag_message *msg, char *err, size_t errlen);
/* Back to the first message. */
void rsd_bag_rewind(rsd_bag *bag);

/* ---- ROS1 serialization (little-endian; strings and arrays uint32 length-prefixed) ---- */

/* A cursor over one serialized message; reads past the end set failed and return zeros, so
 * a deserializer checks once at the end. */
typedef struct rsd_ros_cursor {
        const uint8_t *p;
        size_t len, off;
        bool failed;
} rsd_ros_cursor;

void rsd_ros_cursor_init(rsd_ros_cursor *c, const void *data, size_t len);
uint8_t rsd_ros_u8(rsd_ros_cursor *c);
uint32_t rsd_ros_u32(rsd_ros_cursor *c);
uint64_t rsd_ros_u64(rsd_ros_cursor *c);
float rsd_ros_f32(rsd_ros_cursor *c);
double rsd_ros_f64(rsd_ros_cursor *c);
/* A string or byte array: pointer into the message (not NUL-terminated) and its length. */
const uint8_t *rsd_ros_bytes(rsd_ros_cursor *c, size_t *len);
/* A string copied into buf (truncated, NUL-terminated); returns its full length. */
size_t rsd_ros_string(rsd_ros_cursor *c, char *buf, size_t n);
/* Skip n raw bytes; returns a pointer to them (NULL when failed). */
const uint8_t *rsd_ros_skip(rsd_ros_cursor *c, size_t n);
size_t rsd_ros_left(const rsd_ros_cursor *c);

/* std_msgs/Header. */
typedef struct rsd_ros_header {
        uint32_t seq, sec, nsec;
        char frame_id[64];
} rsd_ros_header;
void rsd_ros_read_header(rsd_ros_cursor *c, rsd_ros_header *h);
