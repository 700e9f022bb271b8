from quadrace_cli.main import main  # the checkout's entry (python cli.py); installed: the quadrace_cli package

if __name__ == "__main__":
    main()
