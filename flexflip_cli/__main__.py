from flexflip_cli.entry import main

main()
