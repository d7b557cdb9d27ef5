from flexflip_cli.cli import main

main()
