project('rsd', 'c', 'cpp',
  version : '0.1.0',
  license : 'MIT',
  meson_version : '>= 1.0.0',
  default_options : [
    'c_std=gnu11',        # c11 breaks <uv.h> (pthread_rwlock_t)
    'cpp_std=c++17',
    'warning_level=2',
    'buildtype=debugoptimized',
    'b_ndebug=if-release',
  ])

cc = meson.get_compiler('c')
add_project_arguments(cc.get_supported_arguments([
    '-Wshadow', '-Wpointer-arith', '-Wstrict-prototypes', '-Wmissing-prototypes',
    '-Wformat=2', '-Wno-unused-parameter', '-Wno-missing-field-initializers',
    '-fno-strict-aliasing', '-D_GNU_SOURCE',
  ]), language : 'c')
add_project_arguments('-D_GNU_SOURCE', language : 'cpp')
add_project_arguments('-DRSD_VERSION="' + meson.project_version() + '"', language : ['c', 'cpp'])

uv_dep      = dependency('libuv')
usb_dep     = dependency('libusb-1.0')
cjson_dep   = dependency('libcjson')
sqlite_dep  = dependency('sqlite3')
opencv_dep  = dependency('opencv4')
openblas_dep = dependency('openblas')
m_dep       = cc.find_library('m')
thread_dep  = dependency('threads')

# Debian's interpreter, which has python3-numpy; a pyenv one first on PATH may not.
python = find_program('/usr/bin/python3', 'python3')

inc = include_directories('.')

# rsd-common: framing, JSON-RPC message helpers, logging. Used by rsdd, rsdctl and tests.
rsd_common = static_library('rsd-common',
  'proto/framing.c', 'proto/message.c', 'common/log.c', 'common/util.c',
  include_directories : inc,
  dependencies : [cjson_dep])
rsd_common_dep = declare_dependency(link_with : rsd_common, include_directories : inc,
  dependencies : [cjson_dep])

install_data('README.md', 'proto/PROTOCOL.md', install_dir : get_option('datadir') / 'doc' / 'rsd')

subdir('schema')
subdir('daemon')
subdir('client')
subdir('systemd')
subdir('tests')
