from hybridmech.cli import main

main()
