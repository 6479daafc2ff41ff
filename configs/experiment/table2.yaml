# Table II: ensemble compositions, each with the same sampler.
name: table2
default_name: table2
method: mbrm
compositions: [4x_mixed, 1x_mixed, 3x_lapred, 3x_laformer, 3x_pgp, dropout_lapred, dropout_laformer, dropout_pgp]
