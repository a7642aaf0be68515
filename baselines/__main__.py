from baselines.methods import main, parse_args

main(parse_args(), restore_signals=False)
