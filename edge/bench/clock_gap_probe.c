/* Benchmark probe: does this machine charge the time its thread is not run to the thread's
 * CPU clock? Under SCHED_FIFO 80 on one core, spins 2 ms of every 10 ms (the agent loop's
 * pattern; a spin without pauses would meet the kernel's RT throttling instead) for N seconds,
 * reading the wall and the thread CPU clocks back to back. Every gap of the wall clock over
 * 1 ms is a period in which the loop was not running; the CPU clock over the same gap says
 * whether the kernel saw it (a preemption: not counted) or not (the host's scheduling of the
 * virtual CPU, charged to whatever the guest was running).
 * gcc -O2 -o /tmp/clock_gap_probe edge/bench/clock_gap_probe.c && /tmp/clock_gap_probe 120 0 */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static double t(clockid_t c){struct timespec s;clock_gettime(c,&s);return s.tv_sec*1e6+s.tv_nsec*1e-3;}
static long steal(){FILE*f=fopen("/proc/stat","r");long v[10]={0};fscanf(f,"cpu %ld %ld %ld %ld %ld %ld %ld %ld",&v[0],&v[1],&v[2],&v[3],&v[4],&v[5],&v[6],&v[7]);fclose(f);return v[7];}
int main(int argc,char**argv){
  double secs=atof(argv[1]); cpu_set_t cs; CPU_ZERO(&cs); CPU_SET(atoi(argv[2]),&cs); sched_setaffinity(0,sizeof cs,&cs);
  struct sched_param p={.sched_priority=80}; if(sched_setscheduler(0,SCHED_FIFO,&p))perror("fifo");
  long s0=steal(); double w0=t(CLOCK_MONOTONIC),c0=t(CLOCK_THREAD_CPUTIME_ID),pw=w0,pc=c0;
  int n=0; double gw=0,gc=0,maxw=0,maxc=0;
  struct timespec next; clock_gettime(CLOCK_MONOTONIC,&next); double spun=0;
  while(pw-w0<secs*1e6){ double start=t(CLOCK_MONOTONIC); pw=start; pc=t(CLOCK_THREAD_CPUTIME_ID);
    while(pw-start<2000){ double w=t(CLOCK_MONOTONIC),c=t(CLOCK_THREAD_CPUTIME_ID);
      if(w-pw>1000){n++;gw+=w-pw;gc+=c-pc;if(w-pw>maxw){maxw=w-pw;maxc=c-pc;}}
      pw=w;pc=c;}
    spun+=pw-start;
    next.tv_nsec+=10000000; if(next.tv_nsec>=1000000000){next.tv_nsec-=1000000000;next.tv_sec++;}
    clock_nanosleep(CLOCK_MONOTONIC,TIMER_ABSTIME,&next,NULL);}
  printf("%.0f s: %d gaps > 1 ms, %.1f ms of wall in them, of which %.1f ms on the thread CPU clock; longest %.1f ms wall / %.1f ms CPU; steal (all vCPUs) %.2f s; spinning %.1f s\n",
    secs,n,gw/1e3,gc/1e3,maxw/1e3,maxc/1e3,(steal()-s0)/100.0,spun/1e6);
}
