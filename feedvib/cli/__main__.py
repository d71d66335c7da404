from feedvib.cli import main

main()
