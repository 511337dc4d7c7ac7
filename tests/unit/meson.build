unit_tests = {
  'framing' : ['test_framing.c'],
  'message' : ['test_message.c'],
  'rpc' : ['test_rpc.c'],
  'store' : ['test_store.c'],
  'sim' : ['test_sim.c'],
}
foreach name, srcs : unit_tests
  exe = executable('test_' + name, srcs,
    dependencies : [rsdd_dep],
    include_directories : inc)
  test(name, exe, suite : 'unit', env : test_env, timeout : 120)
endforeach
