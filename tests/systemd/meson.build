test('systemd-units', python, args : files('test_units.py'), suite : 'integration',
  env : test_env, depends : [rsdd], timeout : 60)
