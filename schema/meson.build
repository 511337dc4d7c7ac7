schema_files = files('001-initial.sql', '002-consolidation.sql', '003-noise-models.sql', '004-vae.sql', '005-job-log.sql', '006-ir.sql')
schema_c = custom_target('schema.c',
  input : ['embed.py'] + schema_files,
  output : 'schema.c',
  command : [python, '@INPUT0@', '@OUTPUT@', schema_files])
