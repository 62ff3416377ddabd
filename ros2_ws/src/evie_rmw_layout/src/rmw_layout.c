// Print, as JSON, the size of each struct evie_ros_common passes to rcl through ctypes and
// the offset and size of each of its fields, as this compiler lays them out from the
// installed headers. Run once at build time by CMakeLists.txt.
#include <stddef.h>
#include <stdio.h>

#include "rcutils/allocator.h"
#include "rcutils/types/uint8_array.h"
#include "rmw/types.h"

#define FIELD(type, field, last) \
  printf("\"%s\": [%zu, %zu]%s", #field, offsetof(type, field), \
    sizeof(((type *)0)->field), (last) ? "" : ", ")
#define OPEN(type) printf("\"%s\": {\"size\": %zu, \"fields\": {", #type, sizeof(type))
#define CLOSE(last) printf("}}%s\n", (last) ? "" : ",")

int main(void)
{
  printf("{\"constants\": {\"RMW_GID_STORAGE_SIZE\": %zu},\n", (size_t)RMW_GID_STORAGE_SIZE);
  printf("\"structs\": {\n");
  OPEN(rmw_gid_t);
  FIELD(rmw_gid_t, implementation_identifier, 0);
  FIELD(rmw_gid_t, data, 1);
  CLOSE(0);
  OPEN(rmw_message_info_t);
  FIELD(rmw_message_info_t, source_timestamp, 0);
  FIELD(rmw_message_info_t, received_timestamp, 0);
  FIELD(rmw_message_info_t, publication_sequence_number, 0);
  FIELD(rmw_message_info_t, reception_sequence_number, 0);
  FIELD(rmw_message_info_t, publisher_gid, 0);
  FIELD(rmw_message_info_t, from_intra_process, 1);
  CLOSE(0);
  OPEN(rcutils_allocator_t);
  FIELD(rcutils_allocator_t, allocate, 0);
  FIELD(rcutils_allocator_t, deallocate, 0);
  FIELD(rcutils_allocator_t, reallocate, 0);
  FIELD(rcutils_allocator_t, zero_allocate, 0);
  FIELD(rcutils_allocator_t, state, 1);
  CLOSE(0);
  OPEN(rcutils_uint8_array_t);
  FIELD(rcutils_uint8_array_t, buffer, 0);
  FIELD(rcutils_uint8_array_t, buffer_length, 0);
  FIELD(rcutils_uint8_array_t, buffer_capacity, 0);
  FIELD(rcutils_uint8_array_t, allocator, 1);
  CLOSE(1);
  printf("}}\n");
  return 0;
}
