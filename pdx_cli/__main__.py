"""``python -m pdx_cli`` (and ``torchrun -m pdx_cli train stage1 …``) runs the pdx command line."""

from pdx_cli.launch import main

main()
